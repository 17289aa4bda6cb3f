"""Cached data sets and view-sequence datasets.

Generation
----------
Each environment (``single``: one chair/car/airplane on a table; ``multi``: two occluding objects of
helmet/mug/bowl/camera) has a train and a test split. Scene ``i`` of a split is generated from its
own seed, ``SeedSequence([seed, env, split, i])``, so splits never share a scene and the same seed
gives byte-identical arrays. Per scene we store all 54 views and ground truth:

==================  ======================  ===================================================
``rgb``             (54, H, W, 3) uint8     shaded color
``depth``           (54, H, W) float16      metric z-depth, 0 on background
``instance``        (54, H, W) uint8        instance id per pixel (0: background / table)
``labels``          (54, S, S, S) uint8     instance labels in the memory frame of each view
``labels_world``    (S, S, S) uint8         instance labels in a world-aligned grid (for LSM)
``categories``      (2,) int8               category index (``config.CATEGORIES``) per object, -1
==================  ======================  ===================================================

Cache
-----
``<cache>/data/<profile>-<hash>/<env>/<split>/shard_XXX.npz`` plus a ``manifest.json`` written
last. The hash covers the data config, the seed and the source of the generating modules
(``generator_version``). Every file is written to a temporary name and
renamed, and the manifest records each shard's content digest, so a partial or corrupted cache is
detected on load and regenerated (never silently used), and a failed run overwrites nothing.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from .camera import ViewSphere
from .config import CATEGORIES, ENVIRONMENTS, DataConfig, config_hash
from .utils import arrays_digest, atomic_path, cache_root

SPLITS = ("train", "test")
FORMAT_VERSION = 1


def scene_rng(seed: int, env: str, split: str, index: int) -> np.random.Generator:
    """The generator of scene ``index`` of ``env``/``split``: independent across splits."""
    _check(env, split)
    ss = np.random.SeedSequence([int(seed), ENVIRONMENTS.index(env), SPLITS.index(split), int(index)])
    return np.random.default_rng(ss)


def _check(env: str, split: str) -> None:
    if env not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {env!r}; allowed: {', '.join(ENVIRONMENTS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; allowed: {', '.join(SPLITS)}")


def make_split_scene(data_cfg: DataConfig, env: str, split: str, index: int, seed: int = 0):
    from .scenes import make_scene

    return make_scene(env, scene_rng(seed, env, split, index), extent=data_cfg.grid_extent)


def generate_scene_record(data_cfg: DataConfig, env: str, split: str, index: int, seed: int = 0) -> dict:
    """Render and voxelize one scene: the arrays of one record (see the module docstring)."""
    from .render import build_ray_scene, render_views
    from .voxels import PartOccupancy

    scene = make_split_scene(data_cfg, env, split, index, seed)
    sphere = ViewSphere.from_config(data_cfg)
    out = render_views(scene, sphere, data_cfg.image_size, ray_scene=build_ray_scene(scene))
    S, E = data_cfg.grid_size, data_cfg.grid_extent
    rotations = [sphere.rotation(v) for v in range(sphere.n_views)] + [np.eye(3)]
    lab = PartOccupancy(scene).labels_in_frames(rotations, S, E)
    cats = np.full(2, -1, dtype=np.int8)
    for k, c in enumerate(scene.categories):
        cats[k] = CATEGORIES.index(c)
    return {
        "rgb": np.round(out["rgb"] * 255).astype(np.uint8),
        "depth": out["depth"].astype(np.float16),
        "instance": out["instance"],
        "labels": lab[:-1],
        "labels_world": lab[-1],
        "categories": cats,
    }


def _worker(args):
    return generate_scene_record(*args)


GENERATOR_MODULES = ("shapes.py", "scenes.py", "render.py", "voxels.py", "camera.py")


def generator_version() -> str:
    """A digest of the source of the modules that generate data: a code change is a new cache."""
    import hashlib

    h = hashlib.sha256()
    for name in GENERATOR_MODULES:
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:12]


def dataset_dir(profile_name: str, data_cfg: DataConfig, seed: int, root: Path | None = None) -> Path:
    key = config_hash(data_cfg, {"seed": seed, "format": FORMAT_VERSION, "code": generator_version()})
    return Path(root or cache_root()) / "data" / f"{profile_name}-{key}"


class SplitCache:
    """The cached arrays of one environment and split, generated on first use."""

    def __init__(self, path: Path, data_cfg: DataConfig, env: str, split: str, seed: int):
        self.path, self.data_cfg, self.env, self.split, self.seed = Path(path), data_cfg, env, split, seed

    @property
    def manifest_path(self) -> Path:
        return self.path / "manifest.json"

    @property
    def n_scenes(self) -> int:
        return int((self.data_cfg.n_train if self.split == "train" else self.data_cfg.n_test)[self.env])

    def _expected_manifest_head(self) -> dict:
        return {"format": FORMAT_VERSION, "env": self.env, "split": self.split, "seed": self.seed,
                "n_scenes": self.n_scenes, "data_config": asdict(self.data_cfg)}

    def is_valid(self, check_digests: bool = False) -> bool:
        """Manifest present, matching the config, every shard file present (and digests, if asked)."""
        try:
            man = json.loads(self.manifest_path.read_text())
        except (OSError, json.JSONDecodeError):
            return False
        head = self._expected_manifest_head()
        if json.loads(json.dumps(head)) != {k: man.get(k) for k in head}:
            return False
        for sh in man.get("shards", []):
            p = self.path / sh["file"]
            if not p.exists() or p.stat().st_size != sh["bytes"]:
                return False
            if check_digests and _load_shard(p)[1] != sh["digest"]:
                return False
        return sum(sh["count"] for sh in man.get("shards", [])) == self.n_scenes

    def generate(self, workers: int = 2, progress: bool = True) -> None:
        """(Re)generate every shard into a fresh folder, then write the manifest last."""
        if self.path.exists():
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True)
        n, size = self.n_scenes, self.data_cfg.shard_size
        shards = []
        bar = tqdm(total=n, desc=f"render {self.env}/{self.split}", disable=not progress)
        # spawn, not fork: a forked child of a Jupyter kernel shares the kernel's ZMQ sockets and
        # can garble its messages (seen as lost outputs under nbval)
        ctx = get_context("spawn")
        pool = ctx.Pool(workers) if workers > 1 else None
        try:
            for s0 in range(0, n, size):
                jobs = [(self.data_cfg, self.env, self.split, i, self.seed) for i in range(s0, min(n, s0 + size))]
                recs = []
                for rec in (pool.imap(_worker, jobs) if pool else map(_worker, jobs)):
                    recs.append(rec)
                    bar.update(1)
                arrays = {k: np.stack([r[k] for r in recs]) for k in recs[0]}
                name = f"shard_{len(shards):03d}.npz"
                with atomic_path(self.path / name, suffix=".npz") as tmp:
                    np.savez_compressed(tmp, **arrays)
                shards.append({"file": name, "count": len(recs), "first": s0,
                               "bytes": (self.path / name).stat().st_size, "digest": arrays_digest(arrays)})
        finally:
            if pool:
                pool.close()
                pool.join()
            bar.close()
        man = dict(self._expected_manifest_head(), shards=shards)
        with atomic_path(self.manifest_path) as tmp:
            tmp.write_text(json.dumps(man, indent=1))

    def ensure(self, workers: int = 2, progress: bool = True) -> "SplitCache":
        if not self.is_valid():
            self.generate(workers=workers, progress=progress)
        return self

    def load(self, workers: int = 2, progress: bool = True) -> dict:
        """All arrays of the split, concatenated over shards; a corrupted shard triggers regeneration."""
        for attempt in range(2):
            self.ensure(workers=workers, progress=progress)
            man = json.loads(self.manifest_path.read_text())
            parts, ok = [], True
            for sh in man["shards"]:
                try:
                    arrays, digest = _load_shard(self.path / sh["file"])
                except Exception:
                    ok = False
                    break
                if digest != sh["digest"]:
                    ok = False
                    break
                parts.append(arrays)
            if ok:
                return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            self.manifest_path.unlink(missing_ok=True)  # corrupted: regenerate once
        raise RuntimeError(f"cache at {self.path} could not be regenerated into a valid state")


def _load_shard(path: Path) -> tuple[dict, str]:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, arrays_digest(arrays)


def get_split(profile, env: str, split: str, seed: int = 0, root: Path | None = None) -> SplitCache:
    """The cache of ``env``/``split`` for a profile (not generated until ``ensure``/``load``)."""
    _check(env, split)
    base = dataset_dir(profile.name, profile.data, seed, root)
    return SplitCache(base / env / split, profile.data, env, split, seed)


class ViewSequenceDataset(Dataset):
    """Sequences of ``T`` views along random adjacent moves, with poses, images and ground truth.

    ``walks_per_scene`` sequences per scene; item ``i`` is scene ``i % n_scenes`` with a walk drawn
    from ``SeedSequence([seed, i])``, so an index always gives the same sequence (train and test
    alike; shuffle the indices for training). Items are dicts of tensors (see :meth:`sample`).
    """

    def __init__(self, arrays: dict, data_cfg: DataConfig, seq_len: int | None = None,
                 walks_per_scene: int = 1, seed: int = 0):
        self.a, self.cfg = arrays, data_cfg
        self.T = int(seq_len or data_cfg.seq_len)
        self.sphere = ViewSphere.from_config(data_cfg)
        self.n_scenes = len(arrays["rgb"])
        self.walks_per_scene, self.seed = int(walks_per_scene), int(seed)
        if self.T < 1 or self.T > self.sphere.n_views:
            raise ValueError(f"seq_len must be in 1..{self.sphere.n_views}, got {self.T}")

    def __len__(self) -> int:
        return self.n_scenes * self.walks_per_scene

    def walk(self, index: int) -> np.ndarray:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(index)]))
        return self.sphere.random_walk(rng, self.T)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.sample(index % self.n_scenes, self.walk(index))

    def sample(self, scene: int, views) -> dict:
        """One sequence of ``scene`` at ``views`` (T,): tensors without the batch dimension.

        rgb (T,3,H,W) float [0,1]; depth (T,1,H,W) metric z-depth; mask (T,1,H,W) {0,1};
        instance (T,1,H,W) int64; views (T,); angles (T,2) degrees; occupancy (1,S,S,S) and
        instance_grid (S,S,S) in the first view's frame; occupancy_world (1,S,S,S);
        object_categories (2,) int64 (-1 for no object); scene () int64.
        """
        v = np.asarray(views, dtype=np.int64)
        a = self.a
        rgb = torch.from_numpy(a["rgb"][scene, v]).permute(0, 3, 1, 2).float().div_(255.0)
        depth = torch.from_numpy(a["depth"][scene, v].astype(np.float32)).unsqueeze(1)
        inst = torch.from_numpy(a["instance"][scene, v].astype(np.int64)).unsqueeze(1)
        lab = torch.from_numpy(a["labels"][scene, v[0]].astype(np.int64))
        return {
            "rgb": rgb,
            "depth": depth,
            "mask": (inst > 0).float(),
            "instance": inst,
            "views": torch.from_numpy(v),
            "angles": torch.from_numpy(self.sphere.all_angles()[v].astype(np.float32)),
            "occupancy": (lab > 0).float().unsqueeze(0),
            "instance_grid": lab,
            "occupancy_world": torch.from_numpy((a["labels_world"][scene] > 0).astype(np.float32)).unsqueeze(0),
            "object_categories": torch.from_numpy(a["categories"][scene].astype(np.int64)),
            "scene": torch.tensor(scene, dtype=torch.int64),
        }


def synthetic_batch(profile, B: int = 2, T: int = 3, seed: int = 0) -> dict:
    """Random tensors in the batch format of :meth:`ViewSequenceDataset.sample` (with the batch
    dimension), random-walk angles on the view sphere, a blob of depth and mask and a box of
    occupancy: for tests and benchmarks of the models without rendering."""
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    H, S, r = profile.data.image_size, profile.data.grid_size, profile.data.radius
    sphere = ViewSphere.from_config(profile.data)
    views = np.stack([sphere.random_walk(rng, T) for _ in range(B)])
    angles = torch.tensor(np.array([[sphere.angles(v) for v in row] for row in views]), dtype=torch.float32)
    # a blob in the middle of the image, so that depth/mask have structure
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(H), indexing="ij")
    blob = (((yy - H / 2) ** 2 + (xx - H / 2) ** 2) < (H / 4) ** 2).float()
    mask = (blob * (torch.rand(B, T, 1, H, H, generator=g) > 0.1)).float()
    depth = mask * (r - 0.2 + 0.2 * torch.rand(B, T, 1, H, H, generator=g))
    occ = torch.zeros(B, 1, S, S, S)
    occ[..., S // 4: 3 * S // 4, S // 4: 3 * S // 4, S // 3: 2 * S // 3] = 1.0
    inst = occ[:, 0].long()
    inst[..., : S // 2] *= 2
    return {"rgb": torch.rand(B, T, 3, H, H, generator=g), "depth": depth, "mask": mask, "angles": angles,
            "views": torch.as_tensor(views), "occupancy": occ, "occupancy_world": occ.flip(-1),
            "instance_grid": inst, "object_categories": torch.tensor([[0, 1]] * B)}


def collate(items: list[dict]) -> dict:
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


# ---------------------------------------------------------------------------------------------
# Statistics for notebook 01
# ---------------------------------------------------------------------------------------------

def visibility_study(data_cfg: DataConfig, envs, n_scenes: int, seed: int = 0, walk_len: int = 4,
                     walks_per_scene: int = 8, n_points: int = 1500) -> dict:
    """Per environment: how much of each object's surface a view sees, and coverage along walks.

    Returns ``{env: {"visible": (n_scenes * n_obj, V), "visible_alone": same, "coverage": (walk_len,)}}``
    where coverage[t-1] is the mean share of surface points seen by at least one of the first t views
    of random adjacent-view walks (train-split scenes ``0..n_scenes-1``).
    """
    from .render import build_ray_scene, surface_visibility

    sphere = ViewSphere.from_config(data_cfg)
    res = {}
    for env in envs:
        vis, alone, cov = [], [], []
        for i in tqdm(range(n_scenes), desc=f"visibility {env}", leave=False):
            scene = make_split_scene(data_cfg, env, "train", i, seed)
            r = surface_visibility(scene, sphere, n_points=n_points, seed=i, ray_scene=build_ray_scene(scene))
            vis.append(r["visible"].T)
            alone.append(r["visible_alone"].T)
            rng = np.random.default_rng([seed, i])
            for _ in range(walks_per_scene):
                walk = sphere.random_walk(rng, walk_len)
                for pts in r["points_visible"]:
                    cov.append(np.logical_or.accumulate(pts[walk], axis=0).mean(1))
        res[env] = {"visible": np.concatenate(vis), "visible_alone": np.concatenate(alone),
                    "coverage": np.mean(cov, axis=0)}
    return res


def category_table(arrays: dict) -> str:
    """A text table of object counts per category for ``{(env, split): arrays}``."""
    keys = list(arrays)
    lines = [f"{'category':10s}" + "".join(f"{e + '/' + s:>14s}" for e, s in keys)]
    for ci, cat in enumerate(CATEGORIES):
        counts = [int((arrays[k]["categories"] == ci).sum()) for k in keys]
        if any(counts):
            lines.append(f"{cat:10s}" + "".join(f"{c:14d}" for c in counts))
    lines.append(f"{'scenes':10s}" + "".join(f"{len(arrays[k]['rgb']):14d}" for k in keys))
    return "\n".join(lines)


def plot_category_counts(arrays: dict, ax=None):
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3))
    keys = list(arrays)
    width = 0.8 / len(keys)
    for k, key in enumerate(keys):
        counts = [int((arrays[key]["categories"] == ci).sum()) for ci in range(len(CATEGORIES))]
        ax.bar(np.arange(len(CATEGORIES)) + k * width, counts, width, label="/".join(key))
    ax.set_xticks(np.arange(len(CATEGORIES)) + 0.4 - width / 2, CATEGORIES, rotation=30, fontsize=8)
    ax.set(ylabel="objects", title="objects per category and split")
    ax.legend(fontsize=7)
    return ax
