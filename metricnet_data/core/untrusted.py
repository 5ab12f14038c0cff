"""The one door for untrusted input: every file a user names, and every byte read from one, passes through here.

What each reader used to check for itself, once, in one place:

- paths: :func:`safe_child` (a path stays under its root, with no link on the way), :func:`open_regular` (a
  regular file only: never a FIFO, socket, device or link), :func:`read_bytes` (bounded);
- inflation: :func:`inflate_cap` is the most any stored bytes may become (a small multiple of what is stored, with
  a floor for tiny arrays); :func:`h5_read` (an HDF5 dataset, our shards and RECON files alike), :func:`decompress`
  (bz2 / zstd / lz4 / zlib chunks, streamed and stopped at the cap), :func:`check_zstd_file`,
  :func:`check_torch_zip` (the zip entries of a ``.pth``: declared sizes against stored bytes);
- loaders: :func:`torch_load` (``weights_only=True`` after the zip check), :func:`safetensors_load` and
  :func:`safetensors_shapes` (the header checked against the file first), :func:`yaml_loads` / :func:`yaml_file`
  (no aliases, no tags, bounded size and depth), :func:`json_file`;
- HDF5 errors: :func:`h5_errors` turns h5py's ``RuntimeError`` / ``OSError`` / ``KeyError`` into a named error;
- text: :func:`check_name` (one ``re.fullmatch``, no control characters) and :func:`shown` (anything printed:
  rich markup and terminal escape sequences neutralised, long strings cut).

Every refusal is an :class:`UntrustedInputError` (a ``ValueError``: the CLI prints it and exits 2) naming the file
and the reason. ``tests/test_structure.py`` checks that no other module loads YAML, calls ``torch.load`` or
safetensors, or opens an HDF5 file for reading except through these functions.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
from pathlib import Path

# ------------------------------------------------------------------------------------------------ limits
INFLATE_RATIO = 64  # what stored (compressed) bytes may become, at most
INFLATE_FLOOR = 16 << 20  # ... but any array may be this large (an unwritten or all-zero array of 16 MiB is fine)
MAX_INFLATED = 4 << 30  # and nothing, however large its file, inflates past this in one piece
MAX_CONFIG_BYTES = 4 << 20  # a YAML or JSON configuration file
MAX_YAML_NODES = 200_000  # nodes of one YAML document (no aliases, so nodes are what it costs)
MAX_YAML_DEPTH = 64
MAX_SAFETENSORS_HEADER = 64 << 20
MAX_SHOWN = 200  # characters of one untrusted string in a message


class UntrustedInputError(ValueError):
    """A file or value refused at the door: the message names the file and the reason."""

    def __init__(self, where, reason: str):
        self.where, self.reason = str(where), reason
        super().__init__(f"{plain(str(where), 300)}: {reason}" if where != "" else reason)


# ------------------------------------------------------------------------------------------------ text
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def shown(text, limit: int = MAX_SHOWN) -> str:
    """``text`` safe to print on a terminal through rich: control characters (ESC and the rest of C0/C1, bidi
    overrides) written as ``\\xNN`` escapes, rich markup escaped, and cut to ``limit`` characters with a count."""
    from rich.markup import escape

    s = str(text)
    more = len(s) - limit
    if more > 0:
        s = s[:limit]
    s = _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), s)
    s = escape(s)
    return s + (f"... ({more:,} more characters)" if more > 0 else "")


def plain(text, limit: int = MAX_SHOWN) -> str:
    """``text`` for a reason string or a file (not printed through rich): control characters escaped, cut."""
    s = str(text)
    more = len(s) - limit
    s = _CONTROL.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), s[:limit] if more > 0 else s)
    return s + (f"... ({more:,} more characters)" if more > 0 else "")


def check_name(name, what: str = "name") -> str:
    """A name that becomes one path component or a printed label: 1-128 letters, digits, ``_ . -``, starting with a
    letter or digit, no ``..``, no control characters."""
    n = name if isinstance(name, str) else None
    if n is None or not _NAME.fullmatch(n) or ".." in n:
        raise ValueError(f"{what} {plain(repr(name), 80)} is not allowed: use 1-128 letters, digits, '_', '.' or "
                         f"'-', starting with a letter or digit (no '/', no '..', not absolute), since it becomes a "
                         f"folder name")
    return n


# ------------------------------------------------------------------------------------------------ paths
def safe_child(path, root) -> Path:
    """``path`` (absolute, or relative to ``root``) resolved, checked to stay under ``root``, with no symbolic link
    on the way from ``root`` to it (the root itself may be a link). Refused: ``UntrustedInputError``."""
    root = Path(root)
    rroot = root.resolve()
    p = Path(path)
    if not p.is_absolute():
        p = root / p
    try:
        rel = Path(os.path.abspath(p)).relative_to(os.path.abspath(root))
    except ValueError:
        try:
            rel = Path(os.path.abspath(p)).relative_to(rroot)
        except ValueError:
            raise UntrustedInputError(path, f"outside {root}; refused (only files under it are read)") from None
    if ".." in rel.parts:
        raise UntrustedInputError(path, f"leaves {root} through '..'; refused")
    cur = rroot
    for part in rel.parts:
        cur = cur / part
        try:
            st = os.lstat(cur)
        except FileNotFoundError:
            return rroot.joinpath(*rel.parts)  # what does not exist yet holds no link
        except OSError as e:
            raise UntrustedInputError(path, f"cannot be read ({e.strerror or e})") from None
        if stat.S_ISLNK(st.st_mode):
            raise UntrustedInputError(path, f"reached through a symbolic link ({cur}); links are not followed, "
                                            f"so nothing outside {root} is read")
    return rroot.joinpath(*rel.parts)


def is_regular(path) -> bool:
    """A regular file itself (not through a link; not a FIFO, socket or device)."""
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def open_regular(path, root=None, *, follow: bool = True):
    """The file at ``path`` opened for binary reading, only if it is a regular file (a FIFO would block forever,
    a device never ends). With ``root``, the path must stay under it with no link on the way (:func:`safe_child`);
    ``follow=False`` refuses the file itself being a link. Refused: ``UntrustedInputError``."""
    p = safe_child(path, root) if root is not None else Path(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    if root is not None or not follow:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(str(p), flags)
    except FileNotFoundError:
        raise
    except OSError as e:
        if e.errno == getattr(__import__("errno"), "ELOOP", -1):
            raise UntrustedInputError(path, "a symbolic link; links are not followed") from None
        raise UntrustedInputError(path, f"cannot be opened ({e.strerror or e})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UntrustedInputError(path, "not a regular file (a FIFO, socket or device); refusing to read it")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_bytes(path, root=None, cap: int = MAX_CONFIG_BYTES, *, what: str = "file") -> bytes:
    """All bytes of a regular file, refused past ``cap`` bytes."""
    with open_regular(path, root) as f:
        data = f.read(cap + 1)
    if len(data) > cap:
        raise UntrustedInputError(path, f"larger than {cap:,} bytes, too large for a {what}; refused")
    return data


# ------------------------------------------------------------------------------------------------ inflation
def inflate_cap(stored: int) -> int:
    """The most ``stored`` bytes on disk may become once read or decompressed."""
    return min(MAX_INFLATED, max(INFLATE_FLOOR, INFLATE_RATIO * max(0, int(stored))))


def decompress(data: bytes, codec: str, where, cap: int | None = None) -> bytes:
    """``data`` decompressed with ``codec`` (``bz2``, ``zstd``, ``lz4``, ``zlib``/``gzip``), streamed and refused
    as soon as it passes ``cap`` (default :func:`inflate_cap` of ``len(data)``)."""
    cap = inflate_cap(len(data)) if cap is None else cap
    try:
        if codec == "bz2":
            import bz2

            d = bz2.BZ2Decompressor()
            out = d.decompress(data, max_length=cap + 1)
        elif codec in ("zlib", "gzip"):
            import zlib

            d = zlib.decompressobj(47)  # zlib or gzip header
            out = d.decompress(data, cap + 1)
        elif codec == "zstd":
            out = _zstd_bounded(data, cap)
        elif codec == "lz4":
            import lz4.frame

            d = lz4.frame.LZ4FrameDecompressor()
            out = d.decompress(data, max_length=cap + 1)
        else:
            raise UntrustedInputError(where, f"unknown compression {plain(codec, 40)!r}")
    except UntrustedInputError:
        raise
    except Exception as e:  # noqa: BLE001 - each codec has its own error types for damaged data
        raise UntrustedInputError(where, f"damaged {codec} data ({type(e).__name__}: {plain(e)})") from None
    if len(out) > cap:
        raise UntrustedInputError(where, f"{len(data):,} bytes of {codec} data inflate past {cap:,} bytes "
                                         f"(more than {INFLATE_RATIO}x what is stored): a decompression bomb; refused")
    return out


def _zstd_module():
    try:
        from compression import zstd  # Python 3.14
    except ImportError:
        from backports import zstd
    return zstd


def _zstd_bounded(data: bytes, cap: int) -> bytes:
    zstd = _zstd_module()
    d = zstd.ZstdDecompressor()
    out = bytearray()
    buf = data
    while True:
        piece = d.decompress(buf, max_length=cap + 1 - len(out))
        out += piece
        if len(out) > cap:
            break
        if d.eof:
            rest = d.unused_data
            if not rest:
                break
            d, buf = zstd.ZstdDecompressor(), rest  # the next frame
            continue
        if d.needs_input:
            break
        buf = b""
    return bytes(out)


def check_zstd_file(path, cap: int | None = None) -> int:
    """How many bytes a zstd-compressed file inflates to, streamed in pieces and refused past ``cap`` (default
    :func:`inflate_cap` of its size) before anything writes the inflated copy anywhere."""
    zstd = _zstd_module()
    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        cap = inflate_cap(size) if cap is None else cap
        total = 0
        try:
            with zstd.open(f, "rb") as z:
                while True:
                    piece = z.read(1 << 20)
                    if not piece:
                        break
                    total += len(piece)
                    if total > cap:
                        raise UntrustedInputError(path, f"{size:,} bytes of zstd data inflate past {cap:,} bytes "
                                                        f"(more than {INFLATE_RATIO}x what is stored): a "
                                                        f"decompression bomb; refused")
        except UntrustedInputError:
            raise
        except Exception as e:  # noqa: BLE001
            raise UntrustedInputError(path, f"damaged zstd data ({type(e).__name__}: {plain(e)})") from None
    return total


# ------------------------------------------------------------------------------------------------ HDF5
@contextlib.contextmanager
def h5_errors(where, fix: str = "", error=None):
    """h5py's ``RuntimeError`` / ``OSError`` / ``KeyError`` / ``TypeError`` (a damaged object header, attribute
    heap or B-tree) as a named :class:`UntrustedInputError`, or as ``error(where, reason)`` when given (a reader's
    own error type; refusals of this module inside the block become that type too)."""
    make = error or UntrustedInputError
    try:
        yield
    except UntrustedInputError as e:
        if error is None:
            raise
        raise make(where, e.reason) from None
    except (RuntimeError, OSError, KeyError, TypeError, SystemError) as e:
        if isinstance(e, (FileNotFoundError, PermissionError)) or type(e).__name__ in ("SourceError", "DatasetError"):
            raise
        raise make(where, f"damaged HDF5 data ({type(e).__name__}: {plain(e)})" + (f"; {fix}" if fix else "")
                   ) from None


def foreign_objects(f) -> list[str]:
    """What in an HDF5 file or group reaches outside the file (empty when nothing does), one phrase per object:
    external or soft links, external raw storage, virtual datasets. Any of these would let a crafted file make a
    reader copy bytes from another local file."""
    import h5py

    bad: list[str] = []

    def link(name, lk):
        if isinstance(lk, h5py.ExternalLink):
            bad.append(f"{name} is an external link to {lk.filename}:{lk.path}")
        elif isinstance(lk, h5py.SoftLink):
            bad.append(f"{name} is a soft link to {lk.path}")
        elif not isinstance(lk, h5py.HardLink):
            bad.append(f"{name} is a user-defined link")

    f.visititems_links(link)

    def obj(name, o):
        if isinstance(o, h5py.Dataset):
            if o.external:
                bad.append(f"{name} keeps its data in external files ({', '.join(str(e[0]) for e in o.external)})")
            elif o.is_virtual:
                bad.append(f"{name} is a virtual dataset (its data comes from other files)")

    f.visititems(obj)
    return bad


def describe_foreign(bad: list[str]) -> str:
    return f"refused: {bad[0]}" + (f" (and {len(bad) - 1} more)" if len(bad) > 1 else "")


def h5_open(path, root=None, *, self_contained: bool = True, fix: str = ""):
    """An HDF5 file opened read-only, after :func:`open_regular` accepted it (a regular file, under ``root`` with no
    link on the way when given) and, with ``self_contained``, after :func:`foreign_objects` found nothing that
    reaches other files."""
    import h5py

    with open_regular(path, root):
        pass
    try:
        f = h5py.File(str(path), "r")
    except (OSError, RuntimeError, ValueError) as e:
        raise UntrustedInputError(path, f"not a readable HDF5 file ({plain(e)})" + (f"; {fix}" if fix else "")
                                  ) from None
    if self_contained:
        try:
            with h5_errors(path, fix):
                bad = foreign_objects(f)
        except BaseException:
            f.close()
            raise
        if bad:
            f.close()
            raise UntrustedInputError(path, f"{describe_foreign(bad)}; the file must hold all its data inside "
                                             f"itself, so it is crafted or damaged and nothing was read from it")
    return f


def h5_nbytes(ds) -> int | None:
    """Bytes a fixed-size dataset takes once read (None for variable-length data, read element by element)."""
    import numpy as np

    if ds.dtype.kind == "O" or (ds.dtype.kind == "V" and ds.dtype.fields is None and ds.dtype.itemsize == 0):
        return None
    return int(np.prod(ds.shape, dtype=np.float64) * ds.dtype.itemsize) if ds.shape else ds.dtype.itemsize


def h5_check_inflation(ds, where, rows: int | None = None) -> None:
    """Refuse reading ``rows`` rows (default all) of ``ds`` when that is more than :func:`inflate_cap` of what the
    dataset stores: a compressed, sparse or never-written array that declares far more than it holds."""
    n = h5_nbytes(ds)
    if n is None:
        return
    if rows is not None and ds.shape and ds.shape[0]:
        n = n * min(rows, ds.shape[0]) // ds.shape[0]
    with h5_errors(where):
        stored = ds.id.get_storage_size()
    cap = inflate_cap(stored)
    if n > cap:
        raise UntrustedInputError(where, f"dataset {ds.name!r} declares {tuple(ds.shape)} x {ds.dtype} = {n:,} bytes "
                                         f"but stores {stored:,}: reading it would inflate past {cap:,} bytes "
                                         f"(a memory bomb or a damaged file); refused before reading")


def h5_read(ds, where, sel=()):
    """``ds[sel]`` (default: the whole dataset) after :func:`h5_check_inflation`, h5py errors named."""
    rows = None
    if isinstance(sel, slice) and ds.shape:
        rows = len(range(*sel.indices(ds.shape[0])))
    elif isinstance(sel, (int,)):
        rows = 1
    h5_check_inflation(ds, where, rows)
    with h5_errors(where):
        return ds[sel]


# ------------------------------------------------------------------------------------------------ torch / safetensors
_TORCH_ADVICE = re.compile(r"weights_only\s*=\s*False|WeightsUnpickler|Check the documentation of torch\.load[^\n]*|"
                           r"In PyTorch 2\.6[^\n]*|Please file an issue[^\n]*|\(1\)[^\n]*|\(2\)[^\n]*", re.I)


def check_torch_zip(path) -> None:
    """A ``.pth`` checked before ``torch.load`` allocates anything: a zip (``torch.save`` since PyTorch 1.6) whose
    entries declare at most :func:`inflate_cap` of the bytes they store, or a legacy file whose tensors declare at
    most the file's size of storage (:func:`legacy_torch_storage_bytes`). Refused: ``UntrustedInputError``."""
    import zipfile

    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        if not zipfile.is_zipfile(f):
            f.seek(0)
            declared = legacy_torch_storage_bytes(f, path)
            if declared > size:
                raise UntrustedInputError(path, f"its tensors declare {declared:,} bytes of storage in a {size:,}-byte "
                                                f"file: a memory bomb; refused")
            return
        try:
            with zipfile.ZipFile(f) as z:
                infos = z.infolist()
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
            raise UntrustedInputError(path, f"a damaged zip file ({plain(e)})") from None
    declared = 0
    for i in infos:
        if i.file_size > inflate_cap(i.compress_size) or (i.compress_type != zipfile.ZIP_STORED
                                                          and i.file_size > i.compress_size * INFLATE_RATIO):
            raise UntrustedInputError(path, f"zip entry {plain(i.filename, 80)!r} declares {i.file_size:,} bytes "
                                            f"from {i.compress_size:,} stored: a zip bomb; refused")
        declared += i.file_size
    if declared > inflate_cap(size):
        raise UntrustedInputError(path, f"its zip entries declare {declared:,} bytes in a {size:,}-byte file: "
                                        f"a zip bomb; refused")


_STORAGE_BYTES = {"DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2, "LongStorage": 8,
                  "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1, "BoolStorage": 1,
                  "ComplexFloatStorage": 8, "ComplexDoubleStorage": 16}


def legacy_torch_storage_bytes(f, path) -> int:
    """Bytes the storages of a legacy (pre-zip) torch file declare, read from its pickles without running them
    (``pickletools.genops``): ``torch.load`` allocates each storage at its declared size before reading it, so
    a small crafted file could otherwise ask for any amount of memory."""
    import pickletools

    simple = {"BINUNICODE", "SHORT_BINUNICODE", "UNICODE", "BINUNICODE8", "BINSTRING", "SHORT_BINSTRING", "STRING",
              "BININT", "BININT1", "BININT2", "INT", "LONG", "LONG1", "LONG4", "GLOBAL"}
    consumes_mark = {"SETITEMS", "APPENDS", "LIST", "DICT", "OBJ", "FROZENSET", "ADDITEMS", "INST", "POP_MARK"}
    storages: dict[str, int] = {}
    try:
        for _ in range(3):  # magic number, protocol version, system info
            for _op in pickletools.genops(f):
                pass
        memo: dict = {}
        marks: list[list] = []
        last = None
        for op, arg, _pos in pickletools.genops(f):
            name = op.name
            if name in simple or name == "NONE":
                last = arg
                if marks:
                    marks[-1].append(arg)
            elif name in ("BINPUT", "LONG_BINPUT", "PUT"):
                memo[arg] = last
            elif name == "MEMOIZE":
                memo[len(memo)] = last
            elif name in ("BINGET", "LONG_BINGET", "GET"):
                last = memo.get(arg)
                if marks:
                    marks[-1].append(last)
            elif name == "MARK":
                marks.append([])
            elif name == "TUPLE":
                last = tuple(marks.pop()) if marks else None
                if marks:
                    marks[-1].append(last)
            elif name in consumes_mark:
                if marks:
                    marks.pop()
                last = None
            elif name in ("BINPERSID", "PERSID"):
                pid = last
                if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"
                        and isinstance(pid[1], str) and isinstance(pid[4], int)):
                    raise UntrustedInputError(path, "a legacy torch file whose storages cannot be checked; re-save "
                                                    "it with torch.save(state_dict, FILE)")
                kind = pid[1].split(" ")[-1]
                if kind not in _STORAGE_BYTES:
                    raise UntrustedInputError(path, f"a legacy torch file with a {plain(kind, 40)} storage; refused")
                storages[str(pid[2])] = max(storages.get(str(pid[2]), 0), pid[4] * _STORAGE_BYTES[kind])
                last = None
            elif marks and name not in ("STOP", "PROTO", "FRAME"):
                marks[-1].append(None)  # a value the check does not follow (it never names a storage's size)
                last = None
    except UntrustedInputError:
        raise
    except Exception as e:  # noqa: BLE001 - not a pickle at all
        raise UntrustedInputError(path, f"not a PyTorch file ({type(e).__name__}: {plain(e, 80)})") from None
    return sum(storages.values())


def torch_load(path, *, what: str = "PyTorch file"):
    """``torch.load(path, weights_only=True)`` on the CPU after :func:`check_torch_zip`; anything it cannot read is
    an :class:`UntrustedInputError` (torch's own advice to turn the safety off is not repeated)."""
    import torch

    check_torch_zip(path)
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - unpickling refused, a damaged archive, or not a torch file
        text = _TORCH_ADVICE.sub("", str(e).split("\n\n")[0]).strip(" .:\n")
        raise UntrustedInputError(path, f"cannot be read as a {what} of tensors and plain "
                                        f"values ({type(e).__name__}: {plain(text, 160)}); objects beyond "
                                        f"tensors and plain values are never loaded") from None


_ST_DTYPES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
              "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8, "C64": 8}


def safetensors_header(path) -> dict:
    """The JSON header of a safetensors file, checked against the file: a bounded length, every tensor a known
    dtype with an integer shape whose bytes match its offsets, inside the file."""
    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(8)
        if len(head) < 8:
            raise UntrustedInputError(path, "not a valid safetensors file (shorter than its 8-byte header length)")
        n = int.from_bytes(head, "little")
        if n > min(MAX_SAFETENSORS_HEADER, size - 8):
            raise UntrustedInputError(path, f"not a valid safetensors file (a header of {n:,} bytes in a {size:,}-byte "
                                            f"file)")
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise UntrustedInputError(path, f"not a valid safetensors file (its header is not JSON: {plain(e, 80)})"
                                  ) from None
    if not isinstance(header, dict):
        raise UntrustedInputError(path, "not a valid safetensors file (its header is not a JSON object)")
    body = size - 8 - n
    for k, v in header.items():
        if k == "__metadata__":
            if not isinstance(v, dict) or not all(isinstance(x, str) for x in v.values()):
                raise UntrustedInputError(path, "safetensors __metadata__ must map names to strings")
            continue
        ok = (isinstance(v, dict) and v.get("dtype") in _ST_DTYPES and isinstance(v.get("shape"), list)
              and all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 1 << 40 for d in v["shape"])
              and isinstance(v.get("data_offsets"), list) and len(v["data_offsets"]) == 2
              and all(isinstance(d, int) and not isinstance(d, bool) for d in v["data_offsets"]))
        if ok:
            a, b = v["data_offsets"]
            count = 1
            for d in v["shape"]:
                count *= d
            ok = 0 <= a <= b <= body and b - a == count * _ST_DTYPES[v["dtype"]]
        if not ok:
            raise UntrustedInputError(path, f"not a valid safetensors file (tensor {plain(k, 60)!r}: "
                                            f"{plain(json.dumps(v, default=str), 120)})")
    return header


def safetensors_shapes(path) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the tensors in a safetensors file, from its checked header (nothing is loaded)."""
    return {k: tuple(v["shape"]) for k, v in safetensors_header(path).items() if k != "__metadata__"}


def safetensors_load(path) -> dict:
    """Every tensor of a safetensors file (CPU), after :func:`safetensors_header` accepted it."""
    safetensors_header(path)
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise UntrustedInputError(path, f"not a readable safetensors file ({plain(' '.join(str(e).split()))})"
                                  ) from None


# ------------------------------------------------------------------------------------------------ YAML / JSON
def _yaml_loader():
    import yaml

    class _NotBase60:
        """YAML 1.1 int/float resolvers without base 60: ``4:3`` is the text "4:3", as YAML 1.2 reads it."""

        def __init__(self, regexp):
            self.regexp = regexp

        def match(self, value: str):
            return None if ":" in value else self.regexp.match(value)

    class UntrustedLoader(yaml.SafeLoader):
        """``safe_load`` with no aliases (no billion laughs), no explicit tags, and a bounded node count and depth."""

        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                ev = self.peek_event()
                raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in configuration",
                                                  ev.start_mark)
            ev = self.peek_event()
            tag = getattr(ev, "tag", None)
            if tag not in (None, "!"):
                raise yaml.composer.ComposerError(None, None, f"tags ({plain(tag, 40)}) are not allowed in "
                                                              "configuration", ev.start_mark)
            self._nodes = getattr(self, "_nodes", 0) + 1
            self._depth = getattr(self, "_depth", 0) + 1
            if self._nodes > MAX_YAML_NODES:
                raise yaml.composer.ComposerError(None, None, f"more than {MAX_YAML_NODES:,} values", ev.start_mark)
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested too deeply (more than {MAX_YAML_DEPTH} levels)",
                                                  ev.start_mark)
            try:
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1

    UntrustedLoader.yaml_implicit_resolvers = {
        first: [(tag, _NotBase60(rx) if tag in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float") else rx)
                for tag, rx in resolvers]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    return UntrustedLoader


_LOADER = None


def yaml_loader():
    """The loader class :func:`yaml_loads` uses (a ``yaml.SafeLoader`` subclass)."""
    global _LOADER
    if _LOADER is None:
        _LOADER = _yaml_loader()
    return _LOADER


def yaml_loads(text: str, where="configuration"):
    """One YAML document from untrusted text: safe constructors only, no aliases, no tags, no base-60 numbers,
    at most :data:`MAX_CONFIG_BYTES` long. Raises ``yaml.YAMLError`` (what callers already handle)."""
    import yaml

    if len(text) > MAX_CONFIG_BYTES:
        raise yaml.YAMLError(f"{plain(where)}: longer than {MAX_CONFIG_BYTES:,} characters")
    try:
        return yaml.load(text, Loader=yaml_loader())  # a SafeLoader subclass: no object construction
    except RecursionError:
        raise yaml.YAMLError("nested too deeply") from None


def yaml_file(path, root=None, *, what: str = "configuration file") -> dict:
    """A YAML mapping from a regular file (bounded, :func:`yaml_loads`); ``ValueError`` naming the file."""
    import yaml

    p = Path(path)
    if not p.exists() and not p.is_symlink():
        raise FileNotFoundError(f"{p}: no such {what}")
    data = read_bytes(p, root, MAX_CONFIG_BYTES, what=what)
    try:
        out = yaml_loads(data.decode("utf-8"), p)
    except UnicodeDecodeError:
        raise UntrustedInputError(p, f"not UTF-8 text; not a {what}") from None
    except yaml.YAMLError as e:
        raise UntrustedInputError(p, f"not valid YAML ({plain(e, 300)})") from None
    if out is None:
        return {}
    if not isinstance(out, dict):
        raise UntrustedInputError(p, f"expected a mapping at the top level of the {what}, got a "
                                     f"{type(out).__name__}")
    return out


def json_file(path, root=None, *, cap: int = MAX_CONFIG_BYTES, what: str = "JSON file", mapping: bool = True):
    """A JSON document from a regular file (bounded; NaN and infinities refused); ``ValueError`` naming the file."""
    data = read_bytes(path, root, cap, what=what)

    def _const(c):
        raise ValueError(f"{c} is not a number JSON allows")

    try:
        out = json.loads(data.decode("utf-8"), parse_constant=_const)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise UntrustedInputError(path, f"not valid JSON ({plain(e, 120)}); the {what} is damaged") from None
    if mapping and not isinstance(out, dict):
        raise UntrustedInputError(path, f"holds a JSON {type(out).__name__}, expected an object; the {what} is "
                                        f"damaged")
    return out
