"""Cost of the procedural generators: milliseconds per scene (generation alone, and with the navigable grid that
synth builds next), triangles, materials and texture memory, for each generator.

    python benchmarks/procedural.py [--scenes 20] [--generators rooms-v1,rooms-v2]

Wall-clock and CPU milliseconds (the machine may be shared). It prints numbers; it asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--generators", default="rooms-v1,rooms-v2")
    ap.add_argument("--grid", action="store_true", help="also time build_navgrids on each scene")
    args = ap.parse_args()

    from metricnet_data.sim.navgrid import build_navgrids
    from metricnet_data.sim.procedural import generate_scene
    from metricnet_data.sim.render import Renderer

    generate_scene(0, generator="rooms-v2")  # imports and first-call costs out of the timing
    print(f"{'generator':>9} {'ms/scene':>9} {'CPU ms':>7} {'grid ms':>8} {'triangles':>10} {'materials':>9} "
          f"{'texture MB':>10}")
    base = None
    for gen in args.generators.split(","):
        wall, cpu, grid, faces, mats, tex = [], [], [], [], [], []
        for seed in range(args.scenes):
            t0, c0 = time.perf_counter(), time.process_time()
            s = generate_scene(seed, generator=gen)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            faces.append(s.num_faces)
            mats.append(len(s.materials))
            tex.append(sum(m.image.nbytes for m in s.materials if m.image is not None) / 1e6)
            if args.grid:
                t0 = time.perf_counter()
                build_navgrids(s, None, Renderer(s, threads=1))
                grid.append(time.perf_counter() - t0)
        ms = 1000 * float(np.median(wall))
        base = base or ms
        g = f"{1000 * float(np.median(grid)):8.0f}" if grid else f"{'-':>8}"
        print(f"{gen:>9} {ms:9.1f} {1000 * float(np.median(cpu)):7.1f} {g} {int(np.median(faces)):10d} "
              f"{int(np.median(mats)):9d} {float(np.max(tex)):10.2f}   ({ms / base:.1f}x the first)")


if __name__ == "__main__":
    main()
