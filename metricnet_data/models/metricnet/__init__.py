"""MetricNet, the scale network (``scalenet`` on the command line): ``model`` (ours) and ``released_arch`` (the
authors' released architecture under its original parameter names)."""
