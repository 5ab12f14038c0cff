"""JPEG frames: decoding without libjpeg's stderr chatter (``decode``; ``decodes``, the reduced-scale check
``store.verify`` makes) and a structural check that needs no decode (``structure_problem``, what ingest runs on
every copied frame). Below both the readers (``sources``) and the store, which share it."""

from __future__ import annotations

import contextlib
import os
import re
import struct
import threading

import numpy as np


_STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def quiet_stderr():
    """Silence file descriptor 2 for a moment: libjpeg prints its warnings ("unknown JFIF revision", "Corrupt
    JPEG data: ...") straight to stderr, below Python; a frame that does not decode is reported by us instead."""
    with _STDERR_LOCK:
        try:
            saved = os.dup(2)
        except OSError:
            yield
            return
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def decode(b: bytes, flags: int | None = None):
    """cv2.imdecode without libjpeg's stderr chatter; None when the bytes do not decode."""
    import cv2

    with quiet_stderr():
        try:
            return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags)
        except cv2.error:  # e.g. more pixels than OPENCV_IO_MAX_IMAGE_PIXELS (metricnet_data/__init__.py)
            return None


def decodes(b: bytes) -> bool:
    """Whether a JPEG decodes: the check ``verify`` makes, at 1/8 scale (the entropy-coded body is still read in
    full, so a corrupt body fails; about a tenth of the cost of a full decode)."""
    import cv2

    return len(b) > 4 and decode(b, cv2.IMREAD_REDUCED_COLOR_8) is not None


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
MAX_FRAME_PIXELS = 8192 * 8192  # what a frame header may declare (every camera here is far smaller); OpenCV's cap


def jpeg_size(b: bytes) -> tuple[int, int] | None:
    """(width, height) read from the first SOF marker, or None when the header is not a readable JPEG."""
    if not b.startswith(b"\xff\xd8"):
        return None
    i, n = 2, len(b)
    while i + 4 <= n:
        if b[i] != 0xFF:
            return None
        marker = b[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", b[i + 2 : i + 4])
        if marker in _SOF:
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", b[i + 5 : i + 9])
            return int(w), int(h)
        if marker == 0xDA:  # start of scan before any SOF
            return None
        i += 2 + length
    return None


def frame_size_problem(b: bytes) -> str | None:
    """Why a frame's JPEG header is unusable (None when it is fine): it declares no size, a zero size, or more
    than :data:`MAX_FRAME_PIXELS` pixels (which decoding would refuse later, in ``features`` or ``train``)."""
    size = jpeg_size(b)
    if size is None:
        return "no readable JPEG header"
    w, h = size
    if w < 1 or h < 1:
        return f"its JPEG header declares {w}x{h} pixels"
    if w * h > MAX_FRAME_PIXELS:
        return f"its JPEG header declares {w}x{h} pixels, more than the {MAX_FRAME_PIXELS:,} a frame may have"
    return None


# ------------------------------------------------------------------------------------- the structural check
#
# libjpeg (in OpenCV's build, libjpeg-turbo) refuses a JPEG only for what its headers say: markers, segment
# lengths, the frame header, the tables and the scan headers. Damage inside the entropy-coded data is a warning
# to it (the image decodes, with grey or smeared blocks). So a walk over the markers that makes the same header
# checks as the decoder tells, without decoding, whether it would refuse a frame; its cost is one C-speed scan
# of the bytes for markers (about 30 us for a 640x480 frame, against about 0.7 ms for the decode at 1/8 scale).

JPEG_MAX_DIMENSION = 65500  # libjpeg's limit on either side
_MAX_BLOCKS_IN_MCU = 10  # libjpeg's D_MAX_BLOCKS_IN_MCU
_SUPPORTED_SOF = {0xC0: "baseline", 0xC1: "extended", 0xC2: "progressive", 0xC9: "arithmetic",
                  0xCA: "arithmetic progressive"}
_UNSUPPORTED_SOF = {0xC3, 0xC5, 0xC6, 0xC7, 0xC8, 0xCB, 0xCD, 0xCE, 0xCF}  # lossless, hierarchical, JPG
# the first marker inside entropy-coded data: 0xFF followed by neither a stuffed zero, a restart nor a fill byte
_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def _huffman_problem(counts: bytes, values: bytes, dc: bool) -> str | None:
    """What libjpeg says of a Huffman table when a scan first uses it (``jpeg_make_d_derived_tbl``)."""
    # canonical codes: after the codes of length l, the next free code must stay below 2**l (an all-ones
    # code of any length is refused)
    code = 0
    seen = False
    for length, k in enumerate(counts, start=1):
        if k:
            seen = True
        if seen:
            code += k
            if code >= (1 << length):
                return "a Huffman table assigns more codes than its code lengths allow"
            code <<= 1
    if dc and any(v > 15 for v in values):
        return "a DC Huffman table holds a symbol above 15"
    return None


def structure_problem(b: bytes) -> str | None:
    """Why libjpeg would refuse to decode this JPEG, found without decoding it; None when it would decode.

    Checks what the decoder checks before and between scans: the start marker, every segment's length, one
    supported frame header (8-bit, 1, 3 or 4 components, sampling factors, size within :data:`MAX_FRAME_PIXELS`),
    the quantisation, Huffman and arithmetic-conditioning tables, restart interval, each scan header (components
    declared, tables defined by then or standard, progression parameters, blocks per MCU) and an end marker
    after the last scan. Unknown markers and markers inside the entropy-coded data are refused too (libjpeg
    refuses an unknown marker once it reads it). Bytes between segments are skipped as libjpeg skips them.
    Linear in the length of the data; nothing is allocated beyond the table segments."""
    n = len(b)
    if n < 4 or b[0] != 0xFF or b[1] != 0xD8 or b[2] != 0xFF:  # OpenCV knows a JPEG by FF D8 FF
        return "no JPEG start-of-image marker (FF D8 FF)"
    i = 2
    frame = None  # (process marker, {component id: (h, v, quant table)}, order of ids)
    quant: set[int] = set()
    huff: dict[tuple[int, int], tuple[bytes, bytes]] = {}  # (class 0 DC / 1 AC, index) -> (counts, values)
    checked: dict[tuple[int, int], str | None] = {}
    latched: set[int] = set()  # components whose quantisation table the decoder has taken
    scans = 0
    while True:
        j = b.find(b"\xff", i)  # bytes before a marker: skipped, as libjpeg does (with a warning)
        if j < 0:
            return f"no end-of-image marker after byte {i} (the data is truncated)"
        k = j + 1
        while k < n and b[k] == 0xFF:  # fill bytes
            k += 1
        if k >= n:
            return "no end-of-image marker (the data is truncated)"
        m = b[k]
        i = k + 1
        if m == 0x00 or m == 0x01 or 0xD0 <= m <= 0xD7:  # a stuffed zero, TEM or a restart: no segment
            continue
        if m == 0xD9:
            if frame is None or scans == 0:
                return "an end-of-image marker before any image data (no frame header or no scan)"
            return None
        if m == 0xD8:
            return f"a second start-of-image marker at byte {j}"
        if i + 2 > n:
            return f"marker 0x{m:02X} at byte {j} is cut off (the data is truncated)"
        length = (b[i] << 8) | b[i + 1]
        if length < 2:
            return f"marker 0x{m:02X} at byte {j} declares a segment length of {length}"
        if i + length > n:
            return f"the segment of marker 0x{m:02X} at byte {j} runs past the end of the data (truncated)"
        seg = b[i + 2 : i + length]
        i += length
        if m in _SUPPORTED_SOF:
            if frame is not None:
                return f"a second frame header (marker 0x{m:02X}) at byte {j}"
            if len(seg) < 6:
                return "the frame header is too short"
            precision, height, width, nc = seg[0], (seg[1] << 8) | seg[2], (seg[3] << 8) | seg[4], seg[5]
            if len(seg) != 6 + 3 * nc:
                return f"the frame header's length does not match its {nc} components"
            if precision != 8:
                return f"the frame header declares {precision}-bit samples; only 8-bit JPEG decodes here"
            if width < 1 or height < 1:
                return f"the frame header declares {width}x{height} pixels"
            if width > JPEG_MAX_DIMENSION or height > JPEG_MAX_DIMENSION or width * height > MAX_FRAME_PIXELS:
                return (f"the frame header declares {width}x{height} pixels, more than a frame may have "
                        f"({MAX_FRAME_PIXELS:,} pixels, {JPEG_MAX_DIMENSION} a side)")
            if nc not in (1, 3, 4):
                return f"the frame header declares {nc} components; a frame has 1 (grey), 3 (colour) or 4 (CMYK)"
            comps: dict[int, tuple[int, int, int]] = {}
            for c in range(nc):
                cid, hv, tq = seg[6 + 3 * c], seg[7 + 3 * c], seg[8 + 3 * c]
                h, v = hv >> 4, hv & 15
                if cid in comps:
                    return f"the frame header declares component {cid} twice"
                if not (1 <= h <= 4 and 1 <= v <= 4):
                    return f"component {cid} has sampling factors {h}x{v} (1 to 4 each)"
                if tq > 3:
                    return f"component {cid} names quantisation table {tq} (0 to 3)"
                comps[cid] = (h, v, tq)
            hmax = max(h for h, _, _ in comps.values())
            vmax = max(v for _, v, _ in comps.values())
            if any(hmax % h or vmax % v for h, v, _ in comps.values()):
                return "the components' sampling factors are not whole multiples of each other"
            frame = (m, comps)
        elif m in _UNSUPPORTED_SOF:
            return f"the frame uses the lossless or hierarchical JPEG process (marker 0x{m:02X}), which is not supported"
        elif m == 0xDB:  # quantisation tables
            p = 0
            while p < len(seg):
                pq, tq = seg[p] >> 4, seg[p] & 15
                size = 64 * (2 if pq else 1)
                if pq > 1 or tq > 3:
                    return f"a quantisation table with precision {pq} and index {tq} (0-1 and 0-3)"
                if p + 1 + size > len(seg):
                    return "a quantisation table segment is shorter than its tables"
                quant.add(tq)
                p += 1 + size
        elif m == 0xC4:  # Huffman tables
            p = 0
            while p < len(seg):
                tc, th = seg[p] >> 4, seg[p] & 15
                if tc > 1 or th > 3:
                    return f"a Huffman table with class {tc} and index {th} (0-1 and 0-3)"
                if p + 17 > len(seg):
                    return "a Huffman table segment is shorter than its tables"
                counts = seg[p + 1 : p + 17]
                total = sum(counts)
                if total > 256 or p + 17 + total > len(seg):
                    return "a Huffman table declares more symbols than it holds (or more than 256)"
                huff[(tc, th)] = (counts, seg[p + 17 : p + 17 + total])
                checked.pop((tc, th), None)
                p += 17 + total
        elif m == 0xCC:  # arithmetic conditioning
            if len(seg) % 2:
                return "an arithmetic-conditioning segment has an odd length"
            for p in range(0, len(seg), 2):
                t, val = seg[p], seg[p + 1]
                if (t >> 4) > 1:
                    return f"an arithmetic-conditioning table with class {t >> 4} (0 or 1)"
                if (t >> 4) == 0 and (val & 15) > (val >> 4):
                    return "an arithmetic-conditioning DC table with its lower bound above the upper"
        elif m == 0xDD:  # restart interval
            if len(seg) != 2:
                return "a restart-interval segment of the wrong length"
        elif m == 0xDA:  # start of scan
            if frame is None:
                return "a scan before the frame header"
            process, comps = frame
            if not seg or not 1 <= seg[0] <= 4 or len(seg) != 4 + 2 * seg[0]:
                return "a scan header of the wrong length or component count"
            ns = seg[0]
            ss, se, ah, al = seg[1 + 2 * ns], seg[2 + 2 * ns], seg[3 + 2 * ns] >> 4, seg[3 + 2 * ns] & 15
            used = []
            for c in range(ns):
                cid, tables = seg[1 + 2 * c], seg[2 + 2 * c]
                if cid not in comps:
                    return f"a scan names component {cid}, which the frame header does not declare"
                if cid in (u for u, _ in used):
                    return f"a scan names component {cid} twice"
                used.append((cid, tables))
            progressive = process in (0xC2, 0xCA)
            arithmetic = process in (0xC9, 0xCA)
            if progressive:
                if (ss == 0 and se != 0) or (ss > 0 and (ss > se or se > 63 or ns != 1)) or \
                        (ah and al != ah - 1) or al > 13:
                    return f"a progressive scan with impossible parameters (Ss={ss}, Se={se}, Ah={ah}, Al={al})"
            if ns > 1 and sum(comps[c][0] * comps[c][1] for c, _ in used) > _MAX_BLOCKS_IN_MCU:
                return f"an interleaved scan of more than {_MAX_BLOCKS_IN_MCU} blocks per MCU"
            for cid, tables in used:
                if cid not in latched:
                    if comps[cid][2] not in quant:
                        return f"component {cid} uses quantisation table {comps[cid][2]}, which is not defined"
                    latched.add(cid)
                if arithmetic:
                    continue
                need = []
                if not progressive:
                    need = [(0, tables >> 4), (1, tables & 15)]
                elif ss == 0:
                    need = [(0, tables >> 4)] if ah == 0 else []
                else:
                    need = [(1, tables & 15)]
                for key in need:
                    if key[1] > 3:
                        return f"component {cid} names Huffman table {key[1]} (0 to 3)"
                    if key not in huff:
                        # a sequential scan falls back on the standard tables 0 and 1 (motion-JPEG frames
                        # carry none); a progressive scan has no fallback
                        if progressive or key[1] > 1:
                            return f"component {cid} uses {'DC' if key[0] == 0 else 'AC'} Huffman table {key[1]}, which is not defined"
                        continue
                    if key not in checked:
                        checked[key] = _huffman_problem(*huff[key], dc=key[0] == 0)
                    if checked[key]:
                        return checked[key]
            scans += 1
            found = _NEXT_MARKER.search(b, i)  # the entropy-coded data runs to the next marker
            if found is None:
                return "no end-of-image marker after the last scan (the data is truncated)"
            i = found.start()
        elif 0xE0 <= m <= 0xEF or m == 0xFE or m == 0xDC:  # application data, comment, DNL: skipped
            pass
        else:
            return f"an unknown marker 0x{m:02X} at byte {j}"
