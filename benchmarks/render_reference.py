"""Our textured ray casting against an independent rasteriser (pyrender on OSMesa, unlit) at the same poses.

A procedural scene with every face textured (planar UVs in metres, six 1024^2 noise textures, as in
``benchmarks/synth.py``), pinhole 90 degrees, several poses along a planned path: PSNR (RGB), SSIM (grey) and
range agreement per pose and their mean. ``--out PNG`` writes a side-by-side image (ours | pyrender) of the
first pose.

    PYOPENGL_PLATFORM=osmesa python benchmarks/render_reference.py [--poses 8] [--size 320x240] [--out PNG]

Needs pyrender, pyopengl>=3.1.7 and libosmesa6 (``make reference-renderer``). It prints numbers; it asserts
nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--size", default="320x240", help="WxH")
    ap.add_argument("--seed", type=int, default=3, help="procedural scene seed")
    ap.add_argument("--out", type=Path, default=None, help="side-by-side PNG of the first pose")
    args = ap.parse_args()
    import cv2

    from metricnet_data.sim import reference
    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.navgrid import build_navgrids
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.procedural import generate_scene
    from synth import _poses, textured_version

    why = reference.available()
    if why:
        raise SystemExit(f"pyrender reference renderer unavailable: {why}")
    w, h = (int(x) for x in args.size.lower().split("x"))
    base = generate_scene(args.seed)
    scene = textured_version(base)
    poses = _poses(build_navgrids(base)[0], args.poses * 25, seed=2)[::25]
    cam = Camera.pinhole_fov(w, h, 90.0, height_m=0.8, pitch=0.1)
    r = Renderer(scene, threads=1)
    ps = reference.pyrender_scene(scene)
    rows = []
    print(f"procedural seed {args.seed}, {scene.num_faces} triangles, {len(scene.materials)} textures; "
          f"{w}x{h} pinhole 90 deg")
    print(f"{'pose':>26} {'PSNR dB':>8} {'SSIM':>6} {'|range diff| median / p99 (m)':>31} {'both see':>8}")
    for i, (x, y, yaw) in enumerate(poses):
        ours, depth = r.render(x, y, yaw, cam)
        ref, ref_depth = reference.render(scene, cam, x, y, yaw, ps=ps)
        m = reference.compare(ours, depth, ref, ref_depth)
        rows.append(m)
        print(f"({x:7.2f}, {y:7.2f}, {yaw:6.2f}) {m['psnr']:8.2f} {m['ssim']:6.3f} "
              f"{m['depth_median_m']:15.6f} / {m['depth_p99_m']:.4f} {m['depth_agree']:8.3f}")
        if i == 0 and args.out is not None:
            gap = np.full((h, 4, 3), 255, np.uint8)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(args.out), np.concatenate([ours, gap, ref], axis=1)[..., ::-1])
    print(f"mean PSNR {np.mean([m['psnr'] for m in rows]):.2f} dB, mean SSIM {np.mean([m['ssim'] for m in rows]):.3f}, "
          f"median |range diff| {np.median([m['depth_median_m'] for m in rows]):.6f} m")
    r.close()


if __name__ == "__main__":
    main()
