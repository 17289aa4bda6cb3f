"""Tests of garnet_lib.models: shapes, the GRU's equations, LSM's projection, training signal, bf16."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from garnet_lib import camera
from garnet_lib.camera import Grid, ViewSphere
from garnet_lib.config import get_profile
from garnet_lib.testing import project as reference_project, synthetic_batch
from garnet_lib.utils import bf16_supported
from garnet_lib.models import (
    LSM, MODEL_NAMES, ConvGRU3d, DepthNet, GRNN, LSTMBaseline, MaxPoolMemory, MeanPoolMemory, PolicyNet, UNet2d,
    UNet3d, build_model, contrastive_embedding_loss, depthnet_loss, downsample_labels, occupancy_loss,
    project_world_grid, run_memory, target_for,
)

torch.set_num_threads(2)
SMOKE = get_profile("smoke")


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(SMOKE)


# ---------------------------------------------------------------------------------------------
# shapes and interface
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", MODEL_NAMES)
def test_output_shapes(name, batch):
    torch.manual_seed(0)
    model = build_model(name, SMOKE)
    out = model(batch)
    B, T = batch["rgb"].shape[:2]
    S = SMOKE.data.grid_size
    assert out["occupancy_logits"].shape == (B, T, 1, S, S, S)
    assert out["occupancy_logits"].dtype == torch.float32
    assert torch.isfinite(out["occupancy_logits"]).all()
    assert model.output_frame == ("world" if name.startswith("lsm") else "reference")
    assert target_for(model, batch) is batch["occupancy_world" if name.startswith("lsm") else "occupancy"]
    if name.startswith("grnn") or name.startswith("lsm"):
        C = SMOKE.model.gru_channels if name.startswith("grnn") else SMOKE.model.lsm_feature_channels
        assert out["memory_states"].shape == (B, T, C, S, S, S)
    if name == "grnn_learnt_depth":
        H = SMOKE.data.image_size
        for k in ("inv_depth", "mask_logits", "depth_pred", "mask_pred"):
            assert out[k].shape == (B, T, 1, H, H)


def test_segmentation_and_policy_shapes(batch):
    m = SMOKE.model
    S = SMOKE.data.grid_size
    model = GRNN(SMOKE, with_segmentation=True)
    out = model(batch)
    B, T = batch["rgb"].shape[:2]
    assert out["embeddings"].shape == (B, T, m.embed_dim, S // 2, S // 2, S // 2)
    assert out["class_logits"].shape == (B, T, m.n_classes, S // 2, S // 2, S // 2)
    policy = PolicyNet(SMOKE)
    mem = out["memory_states"][:, -1]
    logits = policy(batch["rgb"][:, -1], mem)
    assert logits.shape == (B, 8)
    # the memory's gradient is stopped
    mem_leaf = mem.detach().requires_grad_()
    policy(batch["rgb"][:, -1], mem_leaf).sum().backward()
    assert mem_leaf.grad is None
    assert all(p.grad is not None for p in policy.memory_branch.parameters())


def test_build_model_unknown_name():
    with pytest.raises(ValueError, match="grnn_learnt_depth.*lsm_depth"):
        build_model("resnet", SMOKE)


def test_unet_halving_errors():
    with pytest.raises(ValueError, match="cannot be halved 3 times"):
        UNet3d(4, 1, (8, 8, 8), 8)(torch.zeros(1, 4, 20, 20, 20))
    with pytest.raises(ValueError, match="cannot be halved 2 times"):
        UNet2d(3, 2, (8, 8))(torch.zeros(1, 3, 30, 30))
    out = UNet3d(4, 1, (8, 8), 8, embed_dim=3, n_classes=2)(torch.zeros(1, 4, 16, 16, 16))
    assert out["out"].shape == (1, 1, 16, 16, 16) and out["embeddings"].shape == (1, 3, 8, 8, 8)
    assert out["class_logits"].shape == (1, 2, 8, 8, 8)
    assert UNet2d(3, 2, (8, 8))(torch.zeros(1, 3, 32, 32)).shape == (1, 2, 32, 32)


# ---------------------------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------------------------

def _reference_gru(gru: ConvGRU3d, x, h):
    """The paper's equations (1)-(2) written out with F.conv3d on the module's weights."""
    C = gru.hidden
    Wg, bg = gru.gates.weight, gru.gates.bias
    Wc, bc = gru.candidate.weight, gru.candidate.bias
    pad = gru.kernel // 2
    pre = F.conv3d(torch.cat([x, h], 1), Wg, bg, padding=pad)
    pu, pr = pre[:, :C], pre[:, C:]
    if gru.norm == "layer":
        pu = F.group_norm(pu, 1, gru.norm_u.weight, gru.norm_u.bias)
        pr = F.group_norm(pr, 1, gru.norm_r.weight, gru.norm_r.bias)
    u, r = torch.sigmoid(pu), torch.sigmoid(pr)
    pc = F.conv3d(torch.cat([x, r * h], 1), Wc, bc, padding=pad)
    if gru.norm == "layer":
        pc = F.group_norm(pc, 1, gru.norm_c.weight, gru.norm_c.bias)
    return u * h + (1 - u) * torch.tanh(pc)


@pytest.mark.parametrize("norm,state_dtype", [("none", "float32"), ("layer", "float32"), ("none", "compute")])
def test_convgru_matches_equations(norm, state_dtype):
    torch.manual_seed(0)
    gru = ConvGRU3d(5, 6, 3, norm=norm, state_dtype=state_dtype)
    if norm == "layer":  # non-trivial affine parameters
        for mod in (gru.norm_u, gru.norm_r, gru.norm_c):
            torch.nn.init.normal_(mod.weight, 1.0, 0.3)
            torch.nn.init.normal_(mod.bias, 0.0, 0.3)
    x, h = torch.randn(2, 5, 6, 7, 8), torch.randn(2, 6, 6, 7, 8)
    got = gru.step(x, h)
    want = _reference_gru(gru, x, h)
    assert got.shape == h.shape
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # from zeros over a short sequence
    xs = torch.randn(2, 3, 5, 6, 7, 8)
    reads, state = run_memory(gru, xs)
    hh = torch.zeros(2, 6, 6, 7, 8)
    for t in range(3):
        hh = _reference_gru(gru, xs[:, t], hh)
        torch.testing.assert_close(reads[:, t], hh, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(state, hh, atol=1e-5, rtol=1e-5)


def test_convgru_update_gate_one_keeps_state():
    torch.manual_seed(1)
    gru = ConvGRU3d(3, 4)
    with torch.no_grad():
        gru.gates.weight.zero_()
        gru.gates.bias[:4] = 60.0  # u = sigmoid(60) = 1 in float32
    h = torch.randn(1, 4, 5, 5, 5)
    out = gru.step(torch.randn(1, 3, 5, 5, 5), h)
    torch.testing.assert_close(out, h, atol=1e-6, rtol=0)
    with torch.no_grad():
        gru.gates.bias[:4] = -60.0  # u = 0: the state is replaced by the candidate
    assert (gru.step(torch.randn(1, 3, 5, 5, 5), h) - h).abs().max() > 0.1


def test_pool_memories():
    xs = torch.randn(2, 4, 3, 4, 4, 4)
    reads, _ = run_memory(MeanPoolMemory(3, 3), xs)
    torch.testing.assert_close(reads[:, -1], xs.mean(1))
    torch.testing.assert_close(reads[:, 1], xs[:, :2].mean(1))
    reads, _ = run_memory(MaxPoolMemory(3, 3), xs)
    torch.testing.assert_close(reads[:, 2], xs[:, :3].amax(1))
    model = GRNN(SMOKE, memory="mean")
    assert model(synthetic_batch(SMOKE, 1, 2))["occupancy_logits"].shape[1] == 2


# ---------------------------------------------------------------------------------------------
# LSM's late unprojection
# ---------------------------------------------------------------------------------------------

def test_lsm_projection_matches_camera_project():
    """A one-hot feature image lands in the world voxels that camera.project maps onto that pixel,
    with exactly the bilinear weights, and the depth channel is the camera z of the voxel."""
    S, E, H = 8, 1.0, 32
    prof = SMOKE.with_overrides(data={"grid_size": S, "image_size": H, "grid_extent": E})
    lsm = LSM(prof.with_overrides(model={"unet3d_channels": (4,), "unet3d_bottleneck": 4}))
    K = camera.intrinsics(H, prof.data.fov_deg)
    centers = camera.voxel_centers(S, E).reshape(-1, 3)  # world grid: [k, j, i] -> (x_i, y_j, z_k)
    for elev, azim in [(20.0, 0.0), (40.0, 140.0), (60.0, 300.0)]:
        T_wc = camera.extrinsics(elev, azim, prof.data.radius)
        # hot pixel: the one containing the projection of a known world point (a voxel center)
        k, j, i = 5, 2, 6
        p = camera.voxel_centers(S, E)[k, j, i]
        uv, z = reference_project(p[None], K, T_wc)
        u0, v0 = int(np.floor(uv[0, 0])), int(np.floor(uv[0, 1]))
        img = torch.zeros(1, 1, H, H)
        img[0, 0, v0, u0] = 1.0
        vol = lsm.unproject(img, torch.tensor([[elev, azim]]))  # (1, 2, S, S, S)
        assert vol.shape == (1, 2, S, S, S)
        # the voxel of the point is lit, with the bilinear weight of the hot pixel's center
        w = (1 - abs(uv[0, 0] - (u0 + 0.5))) * (1 - abs(uv[0, 1] - (v0 + 0.5)))
        assert vol[0, 0, k, j, i].item() == pytest.approx(w, abs=1e-5)
        # and every voxel matches an independent computation from camera.project
        uv_all, z_all = reference_project(centers, K, T_wc)
        wu = np.clip(1 - np.abs(uv_all[:, 0] - (u0 + 0.5)), 0, None)
        wv = np.clip(1 - np.abs(uv_all[:, 1] - (v0 + 0.5)), 0, None)
        inside = (uv_all >= 0).all(1) & (uv_all <= H).all(1) & (z_all > 0)
        want = (wu * wv * inside).reshape(S, S, S)
        np.testing.assert_allclose(vol[0, 0].numpy(), want, atol=1e-5)
        want_z = ((z_all - prof.data.radius) / (E / 2) * inside).reshape(S, S, S)
        np.testing.assert_allclose(vol[0, 1].numpy(), want_z, atol=1e-5)
    grid, Z, valid = project_world_grid(torch.tensor([[20.0, 0.0]]), ViewSphere(radius=2.0, fov_deg=30.0), Grid(S, E), H)
    assert grid.shape == (1, S, S * S, 2) and Z.shape == valid.shape == (1, S, S, S)


# ---------------------------------------------------------------------------------------------
# training signal
# ---------------------------------------------------------------------------------------------

def test_grnn_overfits_tiny_batch():
    torch.manual_seed(0)
    b = synthetic_batch(SMOKE, B=2, T=2, seed=3)
    model = GRNN(SMOKE)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss = occupancy_loss(model(b)["occupancy_logits"], b["occupancy"], pos_weight=2.0)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[1] < losses[0]
    assert losses[-1] < 0.8 * losses[0], losses


def test_gradients_reach_depthnet():
    torch.manual_seed(0)
    b = synthetic_batch(SMOKE, B=1, T=2)
    model = build_model("grnn_learnt_depth", SMOKE)
    out = model(b)
    occupancy_loss(out["occupancy_logits"], b["occupancy"], 2.0).backward(retain_graph=True)
    grads = [p.grad for p in model.depthnet.parameters()]
    assert all(g is not None for g in grads)
    assert sum(g.abs().sum().item() for g in grads) > 0
    # and the depthnet loss trains it too
    model.zero_grad()
    depthnet_loss({"inv_depth": out["inv_depth"], "mask_logits": out["mask_logits"]}, b["depth"], b["mask"]).backward()
    assert model.depthnet.unet.encoder[0][0].weight.grad.abs().sum() > 0


def test_depthnet_outputs_and_loss():
    torch.manual_seed(0)
    net = DepthNet(SMOKE)
    H = SMOKE.data.image_size
    pred = net(torch.rand(2, 3, H, H))
    depth, mask = DepthNet.to_metric(pred)
    assert depth.shape == mask.shape == (2, 1, H, H)
    assert (depth >= net.d_min - 1e-4).all() and (depth <= net.d_max + 1e-4).all()
    assert ((mask > 0) & (mask < 1)).all()
    gt_mask = (torch.rand(2, 1, H, H) > 0.5).float()
    gt_depth = gt_mask * 2.1
    perfect = {"inv_depth": torch.where(gt_mask > 0, 1 / gt_depth.clamp(min=1e-6), torch.rand(2, 1, H, H)),
               "mask_logits": (gt_mask * 2 - 1) * 30.0}
    parts = depthnet_loss(perfect, gt_depth, gt_mask, return_parts=True)
    assert parts["inv_depth"] < 1e-10 and parts["mask"] < 1e-10
    assert depthnet_loss(pred, gt_depth, gt_mask) > 0.1


def test_depthnet_pretrain_mirrors_in_training_only():
    """In training mode each image's prediction is either the plain one or the mirror of the
    prediction on the mirrored image (both kinds occur); in eval mode it is the plain one."""
    torch.manual_seed(0)
    model = build_model("depthnet", SMOKE, flip=True)
    b = synthetic_batch(SMOKE, B=4, T=3)
    x = b["rgb"].reshape((-1,) + tuple(b["rgb"].shape[2:]))
    model.eval()
    with torch.no_grad():
        plain = model.depthnet(x)["inv_depth"]
        mirrored = model.depthnet(x.flip(-1))["inv_depth"].flip(-1)
        assert torch.equal(model(b)["inv_depth"].reshape(plain.shape), plain)
        model.train()  # group norm: the same computation in both modes
        got = model(b)["inv_depth"].reshape(plain.shape)
    assert not torch.allclose(plain, mirrored, atol=1e-5)  # the net is not mirror-symmetric
    is_plain = [torch.allclose(g, p, atol=1e-6) for g, p in zip(got, plain)]
    is_mirror = [torch.allclose(g, m, atol=1e-6) for g, m in zip(got, mirrored)]
    assert all(a != c for a, c in zip(is_plain, is_mirror)), (is_plain, is_mirror)
    assert 0 < sum(is_mirror) < len(is_mirror)
    # without flip (the default), training mode is the plain forward pass
    model.flip = False
    assert torch.equal(model(b)["inv_depth"].reshape(plain.shape), plain)
    assert build_model("depthnet", SMOKE).flip is False


def test_lstm_starts_calibrated(batch):
    torch.manual_seed(0)
    model = LSTMBaseline(SMOKE)
    p = torch.sigmoid(model(batch)["occupancy_logits"]).mean().item()
    assert 0.01 < p < 0.2


# ---------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------

def test_occupancy_loss():
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 1, 4, 4, 4)
    target = (torch.rand(2, 1, 4, 4, 4) > 0.7).float()
    per = occupancy_loss(logits, target, 3.0, per_view=True)
    for t in range(3):
        x, y = logits[:, t], target
        want = -(3.0 * y * F.logsigmoid(x) + (1 - y) * F.logsigmoid(-x)).mean()
        torch.testing.assert_close(per[t], want)
    torch.testing.assert_close(occupancy_loss(logits, target, 3.0), per.mean())
    with pytest.raises(ValueError):
        occupancy_loss(logits[:, 0], target, 1.0)


def test_contrastive_loss():
    s = 4
    inst = torch.zeros(1, s, s, s, dtype=torch.long)
    inst[0, :2, :2, :2] = 1
    inst[0, 2:, 2:, 2:] = 2
    centers = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])  # far apart regions
    emb = centers[inst].permute(0, 4, 1, 2, 3).contiguous()  # (1, 2, s, s, s)
    g = torch.Generator().manual_seed(0)
    assert contrastive_embedding_loss(emb, inst, 64, generator=g).item() == pytest.approx(0.0, abs=1e-3)
    emb_bad = torch.randn(1, 2, s, s, s, generator=g) * 0.3  # everything close: pushes violated
    parts = contrastive_embedding_loss(emb_bad.requires_grad_(), inst, 64, generator=g, return_parts=True)
    assert parts["push"] > 0.3 and parts["loss"] > parts["push"]
    parts["loss"].backward()
    assert emb_bad.grad.abs().sum() > 0
    # a single region: nothing to push or pull
    assert contrastive_embedding_loss(emb, torch.zeros_like(inst), 16).item() == 0.0
    # half-resolution labels: majority, ties to the object
    lab = torch.zeros(1, 4, 4, 4, dtype=torch.long)
    lab[0, :2, :2, :1] = 1  # half of block (0, 0, 0)
    lab[0, 2:, 2:, 2:] = 2
    lab[0, 2, 2, 2] = 0  # 7 of 8
    down = downsample_labels(lab)
    assert down.shape == (1, 2, 2, 2)
    assert down[0, 0, 0, 0] == 1 and down[0, 1, 1, 1] == 2 and down.sum() == 3


# ---------------------------------------------------------------------------------------------
# precision and memory format
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", MODEL_NAMES)
def test_bf16_channels_last_matches_fp32(name, batch):
    torch.manual_seed(0)
    model = build_model(name, SMOKE).eval()
    with torch.no_grad():
        ref = torch.sigmoid(model(batch)["occupancy_logits"])
        model.to(memory_format=torch.channels_last_3d)
        same = torch.sigmoid(model(batch)["occupancy_logits"])  # fp32, channels-last: same numbers
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(batch)
    torch.testing.assert_close(same, ref, atol=1e-4, rtol=1e-4)
    got = torch.sigmoid(out["occupancy_logits"])
    assert got.dtype == torch.float32
    assert (got - ref).abs().max() < 0.05
    assert (got - ref).abs().mean() < 0.005
    conv = next(m for m in model.modules()
                if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d)) and m.kernel_size[0] > 1)
    assert conv.weight.is_contiguous(memory_format=torch.channels_last_3d)


@pytest.mark.parametrize("gru_state", ["compute", "float32"])
def test_bf16_training_step_runs(gru_state):
    torch.manual_seed(0)
    b = synthetic_batch(SMOKE, B=2, T=2)
    model = GRNN(SMOKE, with_segmentation=True, gru_state=gru_state).to(memory_format=torch.channels_last_3d)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(b)
    loss = occupancy_loss(out["occupancy_logits"], b["occupancy"], 2.0)
    loss = loss + contrastive_embedding_loss(out["embeddings"][:, -1], downsample_labels(b["instance_grid"]), 32)
    loss = loss + F.cross_entropy(out["class_logits"][:, -1].mean((2, 3, 4)), b["object_categories"][:, 0])
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in model.parameters())
    assert out["memory_states"].dtype == torch.float32
    assert out["embeddings"].dtype == torch.float32 and torch.isfinite(out["class_logits"]).all()
    policy = PolicyNet(SMOKE).to(memory_format=torch.channels_last_3d)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = policy(b["rgb"][:, -1], out["memory_states"][:, -1])
    assert logits.shape == (2, 8) and logits.dtype == torch.float32 and torch.isfinite(logits).all()


def _grads(model, batch, bf16: bool) -> dict:
    model.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(batch)
    occupancy_loss(out["occupancy_logits"].float(), target_for(model, batch), 2.0).backward()
    return {n: p.grad.float().clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("name", ["grnn", "lstm"])
def test_bf16_weight_gradients_agree_with_fp32(name):
    """Every weight gradient of one step under bf16 autocast (channels_last_3d) is the fp32 one within
    bf16's error, the U-Net's bottleneck (a 3^3 kernel on a 2^3 input) and the 1D-LSTM's small
    deconvolutions included. On an AVX512-BF16 CPU without AMX, oneDNN's bf16 weight gradient of those
    is unrelated to the fp32 one (relative error about 1, or not finite) unless
    ``garnet_lib.models.unet.Conv3d`` computes them in fp32. bf16's own error reaches 0.31 of the norm
    here (the 1D-LSTM's encoders, through its LSTM), hence the bound of 0.5."""
    torch.manual_seed(0)
    prof = get_profile("cpu")  # the smoke profile's bottleneck (fewer channels) does not meet the bug
    b = synthetic_batch(prof, B=4, T=2)
    model = build_model(name, prof).to(memory_format=torch.channels_last_3d)
    ref, got = _grads(model, b, bf16=False), _grads(model, b, bf16=True)
    assert ref.keys() == got.keys()
    bad = {n: round(float((got[n] - g).norm() / g.norm()), 3) for n, g in ref.items()
           if g.norm() > 1e-6 and not (torch.isfinite(got[n]).all() and (got[n] - g).norm() <= 0.5 * g.norm())}
    assert not bad, f"bf16 weight gradients off by (relative norm): {bad}"


def test_small_conv3d_is_nn_conv3d_to_the_bit_elsewhere():
    """``Conv3d`` and ``ConvTranspose3d`` change nothing where the kernel is smaller than the input
    (bf16 or not), nor outside autocast; under bf16 on a tiny input they give bf16's numbers, or fp32's
    where the probe chose fp32."""
    from garnet_lib.models.unet import Conv3d, ConvTranspose3d
    from garnet_lib.utils import cpu_bf16_small_conv_ok

    torch.manual_seed(0)
    for ours, theirs in ((Conv3d(8, 8, 3, padding=1), torch.nn.Conv3d(8, 8, 3, padding=1)),
                         (ConvTranspose3d(8, 8, 4, 2, 1), torch.nn.ConvTranspose3d(8, 8, 4, 2, 1))):
        theirs.load_state_dict(ours.state_dict())
        big, tiny = torch.randn(2, 8, 6, 6, 6), torch.randn(2, 8, 2, 2, 2)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert torch.equal(ours(big), theirs(big))
            small = ours(tiny)
        assert torch.equal(ours(tiny), theirs(tiny))
        assert small.dtype == (torch.bfloat16 if cpu_bf16_small_conv_ok() else torch.float32)


def test_two_step_unprojection_model(batch):
    torch.manual_seed(0)
    model = GRNN(SMOKE, unproject_method="two_step")
    assert model(batch)["occupancy_logits"].shape[:2] == batch["rgb"].shape[:2]


# ---------------------------------------------------------------------------------------------
# the paper profile builds and runs (CPU, batch 1, 2 views)
# ---------------------------------------------------------------------------------------------

#: The paper profile's step runs in the precision the workbook would choose here: bf16 autocast
#: where the CPU has it natively (AMX / AVX512-BF16), fp32 elsewhere, where emulated bf16 took more
#: than 5 minutes for one of these models (an AMD EPYC with AVX2 only). The test ids say which.
PAPER_PRECISION = "bf16" if bf16_supported("cpu") else "fp32"


@pytest.mark.parametrize("name", MODEL_NAMES, ids=lambda n: f"{n}-{PAPER_PRECISION}")
def test_paper_profile_forward_backward(name):
    """The paper profile (64^3 grid, 128x128 images) builds and runs a training step: forward,
    occupancy loss and backward, batch 1, 2 views, channels_last_3d, in :data:`PAPER_PRECISION`."""
    paper = get_profile("paper")
    torch.manual_seed(0)
    model = build_model(name, paper).to(memory_format=torch.channels_last_3d)
    b = synthetic_batch(paper, B=1, T=2)
    t0 = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=PAPER_PRECISION == "bf16"):
        out = model(b)
    S = paper.data.grid_size
    assert out["occupancy_logits"].shape == (1, 2, 1, S, S, S)
    assert torch.isfinite(out["occupancy_logits"]).all()
    occupancy_loss(out["occupancy_logits"], target_for(model, b), 2.0).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)
    print(f"paper {name} ({PAPER_PRECISION}): forward+backward {time.perf_counter() - t0:.1f} s")


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_batch_elements_are_independent(name):
    """Each sequence of a batch gives what it gives alone: images, poses and memory rows line up."""
    torch.manual_seed(0)
    model = build_model(name, SMOKE).eval()
    b = synthetic_batch(SMOKE, B=3, T=3, seed=5)
    b["rgb"] = b["rgb"] * torch.linspace(0.2, 1.0, 3)[:, None, None, None, None]  # distinct sequences
    with torch.no_grad():
        full = model(b)["occupancy_logits"]
        for i in range(3):
            one = model({k: v[i:i + 1] for k, v in b.items()})["occupancy_logits"]
            assert torch.allclose(full[i:i + 1], one, atol=1e-4), (name, i, (full[i:i + 1] - one).abs().max())


@pytest.mark.parametrize("norm", ["none", "layer"])
@pytest.mark.parametrize("state_dtype", ["float32", "compute"])
def test_split_input_gru_equals_concatenated_form(norm, state_dtype):
    """conv([x, h]) = conv_x(x) + conv_h(h): the split form gives the same states and gradients."""
    from garnet_lib.models.memory import run_memory_folded

    torch.manual_seed(0)
    B, T = 2, 3
    gru = ConvGRU3d(5, 4, 3, norm=norm, state_dtype=state_dtype).double()
    xs = torch.randn(T * B, 5, 6, 6, 6, dtype=torch.float64, requires_grad=True)
    ref, ref_state = run_memory_folded(gru, xs, B)
    g_ref = torch.autograd.grad(ref.square().sum(), [xs] + list(gru.parameters()))
    gru.split_input = True
    got, got_state = run_memory_folded(gru, xs, B)
    g_got = torch.autograd.grad(got.square().sum(), [xs] + list(gru.parameters()))
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(got_state, ref_state, rtol=1e-10, atol=1e-10)
    for a, b in zip(g_got, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    # continuing from a given state (the active-vision loop) too
    more = torch.randn(B, 5, 6, 6, 6, dtype=torch.float64)
    a, _ = run_memory_folded(gru, more, B, got_state)
    gru.split_input = False
    b, _ = run_memory_folded(gru, more, B, ref_state)
    torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# the fused ConvGRU (ConvGRU3d(elementwise="fused"), the default) against the plain formulation
# ---------------------------------------------------------------------------------------------

def _reference_sequence(gru: ConvGRU3d, xs, B, h0=None):
    """The equations unrolled with :func:`_reference_gru` (F.conv3d on the module's weights, plain
    autograd), from zeros or ``h0``: time-major rows like :func:`run_memory_folded`."""
    h = torch.zeros((B, gru.hidden) + tuple(xs.shape[2:]), dtype=xs.dtype) if h0 is None else h0
    outs = []
    for xt in xs.split(B, dim=0):
        h = _reference_gru(gru, xt, h)
        outs.append(h)
    return torch.cat(outs, 0)


@pytest.mark.parametrize("state_dtype", ["compute", "float32"])
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("with_state", [False, True])
def test_fused_gru_matches_equations_and_their_gradients(state_dtype, channels_last, with_state):
    """Float32: states and every gradient (inputs, initial state, weights, biases) equal those of the
    equations written out with F.conv3d, to 1e-5 (gradients: 1e-5 + 1e-4 relative); the first view's
    sliced-weight convolution included."""
    from garnet_lib.models.memory import run_memory_folded

    torch.manual_seed(0)
    B, T, ci, C = 2, 3, 5, 6
    gru = ConvGRU3d(ci, C, 3, state_dtype=state_dtype)
    fmt = torch.channels_last_3d if channels_last else torch.contiguous_format
    if channels_last:
        gru.gates.weight.data = gru.gates.weight.data.contiguous(memory_format=fmt)
        gru.candidate.weight.data = gru.candidate.weight.data.contiguous(memory_format=fmt)
    xs = torch.randn(T * B, ci, 6, 7, 8).contiguous(memory_format=fmt).requires_grad_(True)
    h0 = torch.randn(B, C, 6, 7, 8).contiguous(memory_format=fmt).requires_grad_(True) if with_state else None
    G = torch.randn(T * B, C, 6, 7, 8)
    got, state = run_memory_folded(gru, xs, B, h0)
    inputs = [xs] + ([h0] if with_state else []) + list(gru.parameters())
    g_got = torch.autograd.grad((got * G).sum(), inputs)
    want = _reference_sequence(gru, xs, B, h0)
    g_want = torch.autograd.grad((want * G).sum(), inputs)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(state, want[-B:], atol=1e-5, rtol=1e-5)
    # a weight gradient sums about 2000 products, which AVX512 kernels add in another order than the
    # reference's convolutions: 1.2e-5 apart at 0.18 on an AMD EPYC of family 26, hence rtol 1e-4 here
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("state_dtype", ["compute", "float32"])
def test_fused_gru_bf16_same_states_and_gradients_as_accurate(state_dtype):
    """bf16 autocast, channels_last_3d: the fused form gives bitwise the states of the plain one
    (elementwise="autograd"), and gradients as close to float64 as the plain form's (they round
    differently, so they are not bitwise equal)."""
    from garnet_lib.models.memory import run_memory_folded

    torch.manual_seed(0)
    B, T, C = 2, 4, 16
    cl = torch.channels_last_3d
    fused = ConvGRU3d(C, C, 3, state_dtype=state_dtype)
    plain = ConvGRU3d(C, C, 3, state_dtype=state_dtype, elementwise="autograd")
    plain.load_state_dict(fused.state_dict())
    xs = torch.randn(T * B, C, 8, 8, 8).contiguous(memory_format=cl)
    G = torch.randn(T * B, C, 8, 8, 8)

    def run(gru, dtype, amp):
        gru = gru.to(dtype)
        x = xs.to(dtype).requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            reads, _ = run_memory_folded(gru, x, B)
        grads = torch.autograd.grad((reads.to(dtype) * G.to(dtype)).sum(), [x] + list(gru.parameters()))
        gru.float()
        return reads, [g.double() for g in grads]

    exact = run(plain, torch.float64, False)[1]
    r_fused, g_fused = run(fused, torch.float32, True)
    r_plain, g_plain = run(plain, torch.float32, True)
    assert r_fused.dtype == r_plain.dtype
    assert torch.equal(r_fused, r_plain)
    for gf, gp, ge in zip(g_fused, g_plain, exact):
        err_fused, err_plain = ((gf - ge).norm() / ge.norm()).item(), ((gp - ge).norm() / ge.norm()).item()
        assert err_fused < 1.5 * err_plain + 1e-3, (err_fused, err_plain)


def test_tanh_through_float32_is_the_bf16_kernel():
    """_tanh evaluates bf16 through float32: bitwise what torch.tanh gives, for every finite bf16."""
    from garnet_lib.models.memory import _tanh

    bits = torch.arange(-2 ** 15, 2 ** 15, dtype=torch.int32).to(torch.int16)
    x = bits.view(torch.bfloat16)
    x = x[torch.isfinite(x)]
    assert torch.equal(_tanh(x), torch.tanh(x))


def test_fused_grnn_same_logits_as_plain():
    """A whole GRNN under bf16 autocast + channels_last_3d: the fused GRU and the folded
    unprojection give the logits of the plain formulation (same parameters)."""
    torch.manual_seed(0)
    b = synthetic_batch(SMOKE, B=2, T=3)
    model = GRNN(SMOKE).to(memory_format=torch.channels_last_3d).eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        fused = model(b)["occupancy_logits"]
        model.memory.elementwise = "autograd"
        plain = model(b)["occupancy_logits"]
    torch.testing.assert_close(fused, plain, atol=1e-6, rtol=0)
