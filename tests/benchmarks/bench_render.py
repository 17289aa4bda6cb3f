"""Rendering speed: garnet's renderer against raw ``cast_rays`` and Open3D's Filament renderer.

Run: ``.venv/bin/python tests/benchmarks/bench_render.py [--repeats N] [--no-filament]``.
Prints views per second at the ``cpu`` profile's image size (64x64) for
  - raw ``RaycastingScene.cast_rays`` on the same rays (the limit of this renderer),
  - ``render_views`` (RGB with Lambert + ambient + cast shadows, depth, mask, ids),
  - ``render_views`` without shadows,
  - one frame of Open3D's Filament ``OffscreenRenderer`` (needs Debian's mesa-vulkan-drivers;
    run in a subprocess with a time limit, reported as unavailable if it cannot start;
    ``--no-filament`` skips it),
and the time for one scene's 54 views plus its 32^3 ground truth in all 54 frames and the world.
Times are the median (and spread, half the interquartile range) of repeated calls after a warm-up
(:func:`garnet_lib.testing.time_call`); ratios are of medians measured side by side in one run.
Nothing is asserted.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import textwrap

from garnet_lib.testing import time_call

FILAMENT = textwrap.dedent(
    """
    import time, numpy as np
    from garnet_lib.camera import ViewSphere
    from garnet_lib.config import get_profile
    from garnet_lib.data import make_split_scene
    from garnet_lib.utils import import_open3d
    o3d = import_open3d()
    p = get_profile("cpu"); sphere = ViewSphere.from_config(p.data)
    scene = make_split_scene(p.data, "single", "train", 0)
    r = o3d.visualization.rendering.OffscreenRenderer(64, 64)
    mat = o3d.visualization.rendering.MaterialRecord(); mat.shader = "defaultUnlit"
    for k, part in enumerate(scene.objects[0].shape.parts):
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(part.mesh.vertices), o3d.utility.Vector3iVector(part.mesh.faces))
        m.paint_uniform_color(part.color); r.scene.add_geometry(f"p{k}", m, mat)
    K = sphere.intrinsics(64); T = sphere.extrinsics(0)
    r.setup_camera(o3d.camera.PinholeCameraIntrinsic(64, 64, K[0,0], K[1,1], K[0,2], K[1,2]), T)
    r.render_to_image()
    t0 = time.perf_counter(); n = 3
    for v in range(n):
        r.setup_camera(o3d.camera.PinholeCameraIntrinsic(64, 64, K[0,0], K[1,1], K[0,2], K[1,2]), sphere.extrinsics(v))
        img = np.asarray(r.render_to_image())
    print("FRAME_SECONDS", (time.perf_counter() - t0) / n)
    """
)


def filament_frame_seconds(timeout=240):
    try:
        res = subprocess.run([sys.executable, "-c", FILAMENT], capture_output=True, text=True, timeout=timeout,
                             env={"EGL_PLATFORM": "surfaceless", "PATH": "/usr/bin:/bin"})
    except subprocess.TimeoutExpired:
        return None, f"no frame within {timeout} s"
    for line in res.stdout.splitlines():
        if line.startswith("FRAME_SECONDS"):
            return float(line.split()[1]), ""
    return None, (res.stderr.strip().splitlines() or ["failed"])[-1][:160]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per measurement, after one warm-up")
    ap.add_argument("--record-repeats", type=int, default=2,
                    help="timed calls of the whole scene + ground truth record (slow), after one warm-up")
    ap.add_argument("--no-filament", action="store_true",
                    help="skip Open3D's Filament OffscreenRenderer (needs software Vulkan: mesa-vulkan-drivers)")
    ap.add_argument("--filament-timeout", type=float, default=240.0,
                    help="seconds the Filament subprocess may take (default 240)")
    args = ap.parse_args(argv)

    from garnet_lib.camera import ViewSphere
    from garnet_lib.config import get_profile
    from garnet_lib.data import generate_scene_record, make_split_scene
    from garnet_lib.render import Light, build_ray_scene, camera_rays, render_views
    from garnet_lib.utils import import_open3d

    o3d = import_open3d()
    p = get_profile("cpu")
    sphere = ViewSphere.from_config(p.data)
    H, V = p.data.image_size, sphere.n_views
    print(f"one scene, {V} views of {H}x{H}, {o3d.core.Tensor([0]).device}, open3d {o3d.__version__}")
    print("times: median +- spread (half the interquartile range) per call of all "
          f"{V} views; v/s from the median")
    rows = []
    for env in ("single", "multi"):
        scene = make_split_scene(p.data, env, "train", 0)
        rs = build_ray_scene(scene)
        rays = o3d.core.Tensor(camera_rays(sphere, range(V), H))
        t_raw = time_call(lambda: rs.scene.cast_rays(rays), repeats=args.repeats)
        t_full = time_call(lambda: render_views(scene, sphere, H, ray_scene=rs), repeats=args.repeats)
        t_noshadow = time_call(lambda: render_views(scene, sphere, H, ray_scene=rs, light=Light(shadows=False)),
                               repeats=args.repeats)
        t_record = time_call(lambda: generate_scene_record(p.data, env, "train", 0), repeats=args.record_repeats)
        rows.append((env, t_raw, t_full, t_noshadow, t_record))

    def cell(t, width):  # "<v/s> v/s (<ms> +- <ms>)"
        return f"{V / t.median:7.0f} v/s ({t.median * 1e3:6.1f} +- {t.spread * 1e3:4.1f} ms)".rjust(width)

    w = 32
    print(f"{'env':8s} {'raw cast_rays':>{w}s} {'render (shadows)':>{w}s} {'render (no shadow)':>{w}s} "
          f"{'ratio full/raw':>15s} {'scene+GT 32^3':>22s}")
    for env, t_raw, t_full, t_ns, t_rec in rows:
        print(f"{env:8s} {cell(t_raw, w)} {cell(t_full, w)} {cell(t_ns, w)} {t_full.median / t_raw.median:14.2f}x "
              f"{t_rec.median * 1e3:11.0f} +- {t_rec.spread * 1e3:4.0f} ms")
    print("(scene+GT: make the scene, render 54 views, voxelize 54 view frames + the world frame at 32^3)")
    if args.no_filament:
        print("Filament OffscreenRenderer: skipped (--no-filament)")
        return rows
    sec, why = filament_frame_seconds(args.filament_timeout)
    if sec is None:
        print(f"Filament OffscreenRenderer: unavailable here ({why})")
    else:
        t_view = rows[0][2].median / V
        print(f"Filament OffscreenRenderer (unlit, 64x64): {sec:.3f} s/frame = {sec / t_view:.0f}x slower per view "
              "than render_views")
    return rows


if __name__ == "__main__":
    main()
