"""Golden data: the cache key's generator version must follow the generated arrays.

The data cache (and every checkpoint trained on it) is keyed by ``data.GENERATOR_VERSION``, not by
the source of the generating modules, so that a refactor keeps every cache valid. This test is
what makes that safe: it regenerates a few fixed scenes at the smoke sizes and compares every
array with reference arrays committed beside it (``tests/golden/smoke_scenes.npz``), within the
tolerances of :data:`TOLERANCES`, which state what may differ between CPU kinds.

Why tolerances, not byte digests: the floats behind ``rgb`` and ``depth`` come from Open3D's ray
casting (Embree), numpy's vectorized math and OpenBLAS, each of which picks its kernels by the CPU's
instruction sets (AVX2, AVX-512, ...), so their last bits differ between an Intel CPU with AVX-512 /
AMX and an AMD CPU with AVX2 only. A byte digest recorded on one kind failed on the other for
``rgb`` and ``depth`` (5 of 6 scenes), while ``instance``, ``labels``, ``labels_world`` and
``categories`` were equal. A last-bit difference moves a stored value by at most one step of its
type (``rgb`` is rounded to uint8, ``depth`` stored as float16), and a few pixels on a shadow or
silhouette edge may flip. ``python tests/test_golden_data.py --compare`` prints, for each array,
the largest difference and how many values fall outside the value tolerance, on the running
machine (the README's section on CPUs says what differs between the two kinds measured).

When the generated data change on purpose, bump ``GENERATOR_VERSION`` (or
``ROOMS_GENERATOR_VERSION``) and record new references: ``python tests/test_golden_data.py --record``.
"""
from __future__ import annotations

import json

from pathlib import Path

import numpy as np
import pytest

from garnet_lib import data
from garnet_lib.config import ROOMS, get_profile, room_config

REFERENCE = Path(__file__).parent / "golden" / "smoke_scenes.npz"
#: The scenes regenerated: (environment, split, index), at the smoke profile's sizes, seed 0.
SCENES = [("single", "train", 0), ("single", "test", 2), ("multi", "train", 0), ("multi", "test", 3),
          (ROOMS, "train", 0), (ROOMS, "test", 1)]
#: What may differ between CPU kinds, per array: ``value`` is how far a value may move (in its own
#: units: uint8 colour levels for ``rgb``; float16 steps at the reference value for ``depth``,
#: i.e. ``np.spacing``; 0: exact), ``fraction`` the largest share of the array's values that may
#: move further than that (edge pixels whose shadow or hit flips). Anything beyond is a change of
#: the generator.
TOLERANCES = {
    "rgb": {"value": 1, "fraction": 1e-3},
    "depth": {"value": 1, "fraction": 1e-3},
    "instance": {"value": 0, "fraction": 1e-3},
    "labels": {"value": 0, "fraction": 1e-3},
    "labels_world": {"value": 0, "fraction": 1e-3},
    "categories": {"value": 0, "fraction": 0.0},
}


def scene_key(scene) -> str:
    return "/".join(map(str, scene))


def generate(scene) -> dict:
    env, split, index = scene
    return data.generate_scene_record(get_profile("smoke").data, env, split, index, seed=0,
                                      room_cfg=room_config("smoke") if env == ROOMS else None)


def differences(name: str, got: np.ndarray, ref: np.ndarray) -> dict:
    """How ``got`` differs from ``ref`` (one array of a record): ``max`` (the largest difference,
    in the units of :data:`TOLERANCES`), ``outside`` (how many values move further than the value
    tolerance), ``size`` and ``fraction`` (``outside / size``)."""
    if got.shape != ref.shape or got.dtype != ref.dtype:
        raise AssertionError(f"{name}: shape/dtype {got.shape} {got.dtype}, reference {ref.shape} {ref.dtype}")
    diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
    if name == "depth":  # in float16 steps at the reference value
        diff = diff / np.spacing(np.abs(ref)).astype(np.float64)
    outside = int((diff > TOLERANCES[name]["value"]).sum())
    return {"max": float(diff.max()) if diff.size else 0.0, "outside": outside, "size": int(diff.size),
            "fraction": outside / max(diff.size, 1)}


def within_tolerance(name: str, d: dict) -> bool:
    return d["fraction"] <= TOLERANCES[name]["fraction"]


def load_reference() -> tuple[dict, dict]:
    """``(arrays, meta)``: the committed arrays by ``"<scene>/<array>"`` and what they were
    recorded with (generator versions, CPU kind, library versions)."""
    with np.load(REFERENCE) as z:
        arrays = {k: z[k] for k in z.files if k != "meta"}
        meta = json.loads(str(z["meta"]))
    return arrays, meta


def record() -> None:
    """Regenerate the scenes and write :data:`REFERENCE` (compressed, atomically)."""
    import open3d
    import torch

    from garnet_lib.utils import atomic_path, cpu_kind

    arrays = {f"{scene_key(s)}/{k}": v for s in SCENES for k, v in generate(s).items()}
    meta = {"GENERATOR_VERSION": data.GENERATOR_VERSION, "ROOMS_GENERATOR_VERSION": data.ROOMS_GENERATOR_VERSION,
            "cpu": cpu_kind(), "numpy": np.__version__, "torch": torch.__version__, "open3d": open3d.__version__}
    with atomic_path(REFERENCE, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, meta=np.array(json.dumps(meta)), **arrays)
    print(f"recorded {len(arrays)} arrays of {len(SCENES)} scenes in {REFERENCE} ({meta})")


def test_references_belong_to_the_current_version():
    _, meta = load_reference()
    for version in ("GENERATOR_VERSION", "ROOMS_GENERATOR_VERSION"):
        assert meta[version] == getattr(data, version), (
            f"data.{version} is {getattr(data, version)} but {REFERENCE} was recorded with {meta[version]}: "
            "record new references (see this file's docstring)")


@pytest.mark.parametrize("scene", SCENES, ids=scene_key)
def test_generated_arrays_match_the_references(scene):
    ref, _ = load_reference()
    prefix = scene_key(scene) + "/"
    want = {k[len(prefix):]: v for k, v in ref.items() if k.startswith(prefix)}
    got = generate(scene)
    assert set(got) == set(want) == set(TOLERANCES), f"record arrays changed: {sorted(got)} vs {sorted(want)}"
    report = {k: differences(k, got[k], want[k]) for k in got}
    changed = {k: d for k, d in report.items() if not within_tolerance(k, d)}
    version = "ROOMS_GENERATOR_VERSION" if scene[0] == ROOMS else "GENERATOR_VERSION"
    assert not changed, (
        f"the generated arrays of scene {scene} moved beyond the tolerances between CPU kinds "
        f"(TOLERANCES in {__file__}): {changed}. If the change is meant, bump garnet_lib.data.{version} "
        f"(now {getattr(data, version)}; the caches and checkpoints it names are then rebuilt) and record "
        "new references: python tests/test_golden_data.py --record")


@pytest.mark.parametrize("change", ["ambient light", "object scale"])
def test_a_generator_change_without_a_bump_fails(change, monkeypatch):
    """The comparison catches small changes of the generator: 2% more ambient light (every lit
    colour moves by a level or more), objects 1% larger (their depths move by several float16 steps)."""
    from garnet_lib import render

    if change == "ambient light":
        real_render = render.render_views
        brighter = render.Light(ambient=render.Light().ambient * 1.02)
        monkeypatch.setattr(render, "render_views", lambda *a, **kw: real_render(*a, light=brighter, **kw))
    else:
        real_scene = data.make_split_scene

        def larger(*a, **kw):
            sc = real_scene(*a, **kw)
            for obj in sc.objects:
                for part in obj.shape.parts:
                    part.mesh.apply_scale(1.01)
            return sc

        monkeypatch.setattr(data, "make_split_scene", larger)
    scene = ("single", "test", 2)
    ref, _ = load_reference()
    got = generate(scene)
    report = {k: differences(k, got[k], ref[f"{scene_key(scene)}/{k}"]) for k in ("rgb", "depth")}
    assert not all(within_tolerance(k, d) for k, d in report.items()), \
        f"a change of the {change} passed the golden comparison: {report}"


def test_cache_key_follows_the_version_not_the_source(monkeypatch, tmp_path):
    cfg = get_profile("smoke").data
    a = data.dataset_dir("smoke", cfg, 0, tmp_path)
    monkeypatch.setattr(data, "GENERATOR_VERSION", data.GENERATOR_VERSION + 1)
    b = data.dataset_dir("smoke", cfg, 0, tmp_path)
    assert a != b and a.parent == b.parent


def test_rooms_cache_key_follows_their_version_only(monkeypatch, tmp_path):
    prof = get_profile("smoke")
    rooms = data.get_split(prof, ROOMS, "train", root=tmp_path).path
    single = data.get_split(prof, "single", "train", root=tmp_path).path
    monkeypatch.setattr(data, "ROOMS_GENERATOR_VERSION", data.ROOMS_GENERATOR_VERSION + 1)
    assert data.get_split(prof, ROOMS, "train", root=tmp_path).path != rooms
    assert data.get_split(prof, "single", "train", root=tmp_path).path == single


def compare() -> None:
    """Print how this machine's arrays differ from the references, array by array."""
    from garnet_lib.utils import cpu_kind

    ref, meta = load_reference()
    print(f"references recorded on {meta['cpu']}; this machine: {cpu_kind()}")
    worst = {}
    for s in SCENES:
        got = generate(s)
        for k in got:
            d = differences(k, got[k], ref[f"{scene_key(s)}/{k}"])
            w = worst.setdefault(k, {"max": 0.0, "outside": 0, "size": 0})
            w["max"] = max(w["max"], d["max"])
            w["outside"] += d["outside"]
            w["size"] += d["size"]
            print(f"{scene_key(s):<20}{k:<14}max {d['max']:g}  outside {d['outside']} of {d['size']}"
                  f"{'' if within_tolerance(k, d) else '  BEYOND TOLERANCE'}")
    for k, w in worst.items():
        print(f"all scenes  {k:<14}max {w['max']:g}  outside {w['outside']} of {w['size']}")


if __name__ == "__main__":
    from garnet_lib.testing import golden_main

    golden_main(__doc__, record, compare)
