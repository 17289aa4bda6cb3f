"""Rendering speed: garnet's renderer against raw ``cast_rays`` and Open3D's Filament renderer.

Prints views per second at 64x64 for
  - raw ``RaycastingScene.cast_rays`` on the same rays (the limit of this renderer),
  - ``render_views`` (RGB with Lambert + ambient + cast shadows, depth, mask, ids),
  - ``render_views`` without shadows,
  - one frame of Open3D's Filament ``OffscreenRenderer`` (needs Debian's mesa-vulkan-drivers;
    run in a subprocess with a time limit, reported as unavailable if it cannot start),
and the time for one scene's 54 views plus its 32^3 ground truth in all 54 frames and the world.
Ratios are measured side by side in one run; nothing is asserted.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time



def best_of(fn, repeat=5):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


FILAMENT = textwrap.dedent(
    """
    import time, numpy as np, open3d as o3d
    from garnet_lib.camera import ViewSphere
    from garnet_lib.config import get_profile
    from garnet_lib.data import make_split_scene
    from garnet_lib.render import to_o3d_mesh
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


def main():
    import open3d as o3d

    from garnet_lib.camera import ViewSphere
    from garnet_lib.config import get_profile
    from garnet_lib.data import generate_scene_record, make_split_scene
    from garnet_lib.render import build_ray_scene, camera_rays, render_views

    p = get_profile("cpu")
    sphere = ViewSphere.from_config(p.data)
    H = p.data.image_size
    print(f"one scene, {sphere.n_views} views of {H}x{H}, {o3d.core.Tensor([0]).device}, open3d {o3d.__version__}")
    rows = []
    for env in ("single", "multi"):
        scene = make_split_scene(p.data, env, "train", 0)
        rs = build_ray_scene(scene)
        rays = o3d.core.Tensor(camera_rays(sphere, range(sphere.n_views), H))
        t_raw = best_of(lambda: rs.scene.cast_rays(rays))
        t_full = best_of(lambda: render_views(scene, sphere, H, ray_scene=rs))
        t_noshadow = best_of(lambda: render_views(scene, sphere, H, ray_scene=rs,
                                                  light=__import__("garnet_lib.render", fromlist=["Light"]).Light(shadows=False)))
        t_record = best_of(lambda: generate_scene_record(p.data, env, "train", 0), repeat=2)
        rows.append((env, t_raw, t_full, t_noshadow, t_record))
    print(f"{'env':8s} {'raw cast_rays':>16s} {'render (shadows)':>18s} {'render (no shadow)':>19s} {'ratio full/raw':>15s} {'scene+GT 32^3':>14s}")
    for env, t_raw, t_full, t_ns, t_rec in rows:
        V = sphere.n_views
        print(f"{env:8s} {V / t_raw:11.0f} v/s {V / t_full:13.0f} v/s {V / t_ns:14.0f} v/s {t_full / t_raw:14.2f}x {t_rec * 1e3:11.0f} ms")
    print("(scene+GT: make the scene, render 54 views, voxelize 54 view frames + the world frame at 32^3)")
    sec, why = filament_frame_seconds()
    if sec is None:
        print(f"Filament OffscreenRenderer: unavailable here ({why})")
    else:
        t_full = rows[0][2] / sphere.n_views
        print(f"Filament OffscreenRenderer (unlit, 64x64): {sec:.3f} s/frame = {sec / t_full:.0f}x slower per view than render_views")


if __name__ == "__main__":
    main()
