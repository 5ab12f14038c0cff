"""The dataset on disk (format v1): shards, segment index, manifest; writer, reader, verify, export."""
