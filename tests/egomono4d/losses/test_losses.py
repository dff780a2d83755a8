"""The five training losses on hand-built scenes, against values derived independently in NumPy.

Scenes are *affine in pixel coordinates* (X(u, v) = A·[u, v, 1]): bilinear sampling reproduces an affine
map exactly, so a scene whose frames are related by known rigid poses and constant sub-pixel flows has an
exactly zero residual, and a per-pixel perturbation δ gives a residual computable by hand (NumPy bilinear
weights, NumPy eigenvalues for the scale, NumPy drop rule).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from egomono4d.losses import (
    camera_consistency_loss,
    dynamic_area_loss,
    flow_3d_loss,
    shape_loss,
    tracking_3d_loss,
)
from tests.tolerances import F64_RTOL

H, W = 12, 16
SHIFT = 0.3  # flow in pixels along x and y: support {floor, floor + 1} with weights 0.7 / 0.3


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _pose(axis, angle, t):
    pose = np.eye(4)
    pose[:3, :3] = _rotation(axis, angle)
    pose[:3, 3] = t
    return pose


def _affine_scene(frames=3, rows=2, seed=0):
    """Affine point maps (rows, F, H, W, 3) with frames related by camera-to-world poses and SHIFT flows."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], -1)  # (H, W, 3)
    surfaces = np.zeros((rows, frames, H, W, 3))
    poses = np.zeros((rows, frames, 4, 4))
    for r in range(rows):
        A = np.array([[0.05, 0.0, -0.4], [0.0, 0.05, -0.3], [0.002, 0.003, 2.0]]) + 0.003 * rng.standard_normal((3, 3))
        poses[r, 0] = np.eye(4)
        for t in range(1, frames):
            poses[r, t] = poses[r, t - 1] @ _pose(rng.standard_normal(3), 0.05, 0.05 * rng.standard_normal(3))
        for t in range(frames):
            # frame t's pixel q shows the world point of frame 0's pixel q − t·SHIFT
            world = (pix - np.array([t * SHIFT, t * SHIFT, 0])) @ A.T
            cam = (np.linalg.inv(poses[r, t]) @ np.concatenate([world, np.ones((H, W, 1))], -1)[..., None])[..., :3, 0]
            surfaces[r, t] = cam
    return surfaces, poses


def _bilinear(image, x, y):
    """NumPy bilinear sample of image (H, W, C) at continuous pixel coords (x, y) with border clamping of indices."""
    x0, y0 = np.floor(x - 0.5).astype(int), np.floor(y - 0.5).astype(int)
    ax, ay = (x - 0.5) - x0, (y - 0.5) - y0
    out = 0
    for dy, wy in ((0, 1 - ay), (1, ay)):
        for dx, wx in ((0, 1 - ax), (1, ax)):
            yy, xx = np.clip(y0 + dy, 0, H - 1), np.clip(x0 + dx, 0, W - 1)
            out = out + (wy * wx)[..., None] * image[yy, xx]
    return out


def _support(x, y):
    """Integer pixels (rows, cols) with nonzero bilinear weight at (x, y) (interior positions)."""
    x0, y0 = np.floor(x - 0.5).astype(int), np.floor(y - 0.5).astype(int)
    return [(y0 + dy, x0 + dx) for dy in (0, 1) for dx in (0, 1)]


def _scale(points):
    flat = points.reshape(-1, 3)
    return math.sqrt(np.linalg.eigvalsh(np.cov(flat.T, bias=True))[-1])


def _flows(rows, frames):
    px = np.full((rows, frames - 1, H, W, 2), SHIFT)
    return px / np.array([W, H]), -px / np.array([W, H])


def _t(x, dtype=torch.float64):
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def test_flow_3d_exact_scene_is_zero():
    surfaces, poses = _affine_scene()
    fwd, bwd = _flows(2, 3)
    masks = np.ones((2, 3, H, W))
    flow_mask = np.ones((2, 2, H, W))
    flow_mask[..., -1, :] = flow_mask[..., :, -1] = 0  # forward samples past the last centre would clamp
    back_mask = np.ones((2, 2, H, W))
    back_mask[..., 0, :] = back_mask[..., :, 0] = 0
    loss = flow_3d_loss(_t(surfaces), _t(poses), _t(masks), _t(fwd), _t(bwd), _t(flow_mask), _t(back_mask))
    assert float(loss) < 1e-20


def test_flow_3d_value_and_drop_rule_match_numpy():
    rng = np.random.default_rng(1)
    rows, frames = 2, 3
    exact, poses = _affine_scene(frames, rows, seed=3)
    delta = 0.01 * rng.standard_normal(exact.shape)
    surfaces = exact + delta
    fwd, bwd = _flows(rows, frames)
    masks = np.ones((rows, frames, H, W))
    masks[0, 1, 5, 7] = 0.5  # < 0.9: masked
    masks[0, 2, 8, 3] = 0.0
    masks[1, 0, 4, 9] = 0.89
    masks[1, 1, 2, 2] = 0.95  # not masked
    fmask = rng.uniform(0.2, 1, (rows, frames - 1, H, W))
    bmask = rng.uniform(0.2, 1, (rows, frames - 1, H, W))
    fmask[..., -1, :] = fmask[..., :, -1] = 0
    bmask[..., 0, :] = bmask[..., :, 0] = 0
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)

    num = den = 0.0
    for r in range(rows):
        scales = [_scale(surfaces[r, t]) for t in range(frames)]
        for sign, weights in ((+1, fmask), (-1, bmask)):
            x, y = u + sign * SHIFT, v + sign * SHIFT
            # drop: a source pixel whose target sample touches a masked point in ANY pair of the row
            dropped = np.zeros((H, W), bool)
            for t in range(frames - 1):
                target_frame = t + 1 if sign > 0 else t
                bad = masks[r, target_frame] < 0.9
                for yy, xx in _support(x, y):
                    inside = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
                    dropped |= inside & bad[np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)]
            for t in range(frames - 1):
                src, dst = (t, t + 1) if sign > 0 else (t + 1, t)
                rel = np.linalg.inv(poses[r, dst]) @ poses[r, src]
                moved = surfaces[r, src] @ rel[:3, :3].T + rel[:3, 3]
                sampled = _bilinear(surfaces[r, dst], x, y)
                res = np.linalg.norm(sampled - moved, axis=-1) / scales[src]
                w = weights[r, t] * ~dropped
                num += (w * res**2).sum()
                den += w.sum()
    expected = num / den
    loss = flow_3d_loss(_t(surfaces), _t(poses), _t(masks), _t(fwd), _t(bwd), _t(fmask), _t(bmask))
    assert float(loss) == pytest.approx(expected, rel=F64_RTOL)
    # the same in float32 (the training precision)
    loss32 = flow_3d_loss(*(_t(a, torch.float32) for a in (surfaces, poses, masks, fwd, bwd, fmask, bmask)))
    assert loss32.dtype == torch.float32
    assert float(loss32) == pytest.approx(expected, rel=1e-4)


def test_tracking_3d_matches_numpy():
    rng = np.random.default_rng(2)
    rows, frames, n = 2, 3, 40
    exact, poses = _affine_scene(frames, rows, seed=4)
    surfaces = exact + 0.01 * rng.standard_normal(exact.shape)
    # tracks: positions in pixels, moving by SHIFT per frame like the scene; some leave the frame
    start = np.stack([rng.uniform(1, W - 2, n), rng.uniform(1, H - 2, n)], -1)
    start[0] = [0.2, 5.0]  # support touches the border column: border clamping in the surface sample
    px = np.stack([start + t * SHIFT for t in range(frames)], 0)[None].repeat(rows, 0)  # (rows, F, n, 2)
    px[1, 2, 3] = [W + 2.0, 4.0]  # outside the frame
    vis = rng.uniform(size=(rows, frames, n)) > 0.2
    masks = np.ones((rows, frames, H, W))
    pick = rng.uniform(size=masks.shape)
    masks[pick < 0.15] = rng.uniform(0.9, 1, (pick < 0.15).sum())  # soft but not masked
    masks[pick < 0.01] = 0.0  # masked: drops the tracks whose samples touch them
    xy = px / np.array([W, H])

    num = den = 0.0
    for r in range(rows):
        scales = [_scale(surfaces[r, t]) for t in range(frames)]
        sampled = [_bilinear(surfaces[r, t], px[r, t, :, 0], px[r, t, :, 1]) for t in range(frames)]
        masked_copy = np.where((masks[r] < 0.9)[..., None], 1e12, surfaces[r])
        dropped = np.zeros(n, bool)
        for t in range(frames):
            diff = _bilinear(masked_copy[t], px[r, t, :, 0], px[r, t, :, 1]) - sampled[t]
            dropped |= np.linalg.norm(diff, axis=-1) > 1e-4
        # masks sampled with align_corners=True: pixel coordinate = xy·(W − 1), zeros outside
        msamp = []
        for t in range(frames):
            mx, my = xy[r, t, :, 0] * (W - 1), xy[r, t, :, 1] * (H - 1)
            x0, y0 = np.floor(mx).astype(int), np.floor(my).astype(int)
            val = np.zeros(n)
            for dy, wy in ((0, 1 - (my - y0)), (1, my - y0)):
                for dx, wx in ((0, 1 - (mx - x0)), (1, mx - x0)):
                    yy, xx = y0 + dy, x0 + dx
                    ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
                    val += np.where(ok, wy * wx * masks[r, t, np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)], 0)
            outside = (xy[r, t] < 0).any(-1) | (xy[r, t] > 1).any(-1)
            msamp.append(np.where(outside, 0, val))
        for s in range(frames):
            in_frame = ((xy[r, s] >= 0) & (xy[r, s] < 1)).all(-1)
            for t in range(frames):
                if s == t:
                    continue
                rel = np.linalg.inv(poses[r, t]) @ poses[r, s]
                moved = sampled[s] @ rel[:3, :3].T + rel[:3, 3]
                res = (((moved - sampled[t]) / scales[s]) ** 2).sum(-1)
                w = msamp[s] * msamp[t] * (vis[r, s] & vis[r, t] & in_frame) * ~dropped
                num += (w * res).sum()
                den += w.sum()
    loss = tracking_3d_loss(_t(surfaces), _t(poses), _t(masks), _t(xy), torch.as_tensor(vis))
    assert float(loss) == pytest.approx(num / den, rel=F64_RTOL)


def test_dynamic_area_matches_numpy_bce_with_clamped_target():
    rng = np.random.default_rng(3)
    b, f = 2, 3
    masks = (rng.uniform(size=(b, f, H, W)) > 0.3).astype(np.float64)
    flow_px = rng.uniform(-2, 2, (b, f - 1, H, W, 2))
    bwd = flow_px / np.array([W, H])
    weights = rng.uniform(0.01, 0.99, (b, f - 1, H, W))
    weights[0, 0, 0, 0] = 0.0  # log(0): clamped at -100 like torch's BCELoss
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    total = 0.0
    for i in range(b):
        for t in range(f - 1):
            # align_corners=True on the (i + 0.5)/W grid: pixel coordinate = xy·(W − 1)
            mx = (u + flow_px[i, t, ..., 0]) / W * (W - 1)
            my = (v + flow_px[i, t, ..., 1]) / H * (H - 1)
            x0, y0 = np.floor(mx).astype(int), np.floor(my).astype(int)
            warped = np.zeros((H, W))
            for dy, wy in ((0, 1 - (my - y0)), (1, my - y0)):
                for dx, wx in ((0, 1 - (mx - x0)), (1, mx - x0)):
                    yy, xx = y0 + dy, x0 + dx
                    ok = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
                    warped += np.where(ok, wy * wx * masks[i, t, np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)], 0)
            target = np.clip(masks[i, t + 1] * warped, 0, 1)
            p = weights[i, t]
            total += -(target * np.maximum(np.log(np.maximum(p, 1e-300)), -100)
                       + (1 - target) * np.maximum(np.log(1 - p), -100)).sum()  # fmt: skip
    expected = total / (b * (f - 1) * H * W)
    loss = dynamic_area_loss(_t(weights), _t(masks), _t(bwd))
    assert float(loss) == pytest.approx(expected, rel=F64_RTOL)


def test_dynamic_area_target_above_one_is_clamped():
    masks = torch.ones(2, 2, H, W)
    bwd = torch.zeros(2, 1, H, W, 2)
    masks = masks * (1 + 1e-7)  # a warp can give 1.0000001; BCELoss would raise
    loss = dynamic_area_loss(torch.full((2, 1, H, W), 0.5), masks, bwd)
    assert torch.isfinite(loss)


def test_camera_consistency_hand_value():
    K = torch.eye(3).repeat(4, 3, 1, 1)  # B=4, F=3
    K[1, :, 0, 0] += 0.1  # pair 0: |0.1| per frame
    K[3, :, 1, 2] -= 0.2  # pair 1: |0.2| per frame
    # Σ = 3·0.1 + 3·0.2 = 0.9, / (B/2 · F) = 6
    assert float(camera_consistency_loss(K)) == pytest.approx(0.9 / 6)
    with pytest.raises(ValueError, match="pairs"):
        camera_consistency_loss(K[:3])


def _umeyama_numpy(src, dst, w):
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    cov = ((dst - md) * w[:, None]).T @ (src - ms)
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    D = np.diag([1, 1, d])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (w @ ((src - ms) ** 2).sum(-1))
    return s, R, md - s * R @ ms


def test_shape_loss_matches_numpy_umeyama():
    rng = np.random.default_rng(4)
    b, f = 2, 2
    prior = rng.standard_normal((b, f, H, W, 3)) + np.array([0, 0, 3.0])
    pred = np.zeros_like(prior)
    for i in range(b):
        for t in range(f):
            R = _rotation(rng.standard_normal(3), 0.7)
            pred[i, t] = 0.4 * (prior[i, t] @ R.T) + rng.standard_normal(3)  # a similarity of the prior
    pred += 0.05 * rng.standard_normal(pred.shape)
    weights = (rng.uniform(size=(b, f, H, W)) > 0.1).astype(np.float64)
    num = 0.0
    for i in range(b):
        for t in range(f):
            src, dst, w = pred[i, t].reshape(-1, 3), prior[i, t].reshape(-1, 3), weights[i, t].reshape(-1)
            s, R, tr = _umeyama_numpy(src, dst, w)
            num += (w * ((s * src @ R.T + tr - dst) ** 2).sum(-1)).sum()
    expected = num / weights.sum()
    assert float(shape_loss(_t(pred), _t(prior), _t(weights))) == pytest.approx(expected, rel=F64_RTOL)
    # the fit takes any scale of the prediction: the same loss in float32 with the prediction 8,000x larger (a
    # free-scale network drifting while it trains; an absolute zero-scale guard once made this read 0)
    for k in (1.0, 8000.0):
        f32 = float(shape_loss(_t(pred * k).float(), _t(prior).float(), _t(weights).float()))
        assert f32 == pytest.approx(expected, rel=1e-3)
    # an exact similarity is fitted to zero, and pixels with weight 0 do not count
    exact = pred.copy()
    for i in range(b):
        for t in range(f):
            exact[i, t] = 2.0 * prior[i, t] + 1.0
    exact[weights == 0] = 100.0
    assert float(shape_loss(_t(exact), _t(prior), _t(weights))) < 1e-20


def _flow_inputs(frames=3, rows=2, dtype=torch.float64):
    surfaces, poses = _affine_scene(frames, rows, seed=5)
    surfaces = surfaces + 0.01 * np.random.default_rng(5).standard_normal(surfaces.shape)
    fwd, bwd = _flows(rows, frames)
    masks = np.ones((rows, frames, H, W))
    fm = np.ones((rows, frames - 1, H, W))
    return [_t(a, dtype) for a in (surfaces, poses, masks, fwd, bwd, fm, fm)]


@pytest.mark.parametrize("bad", ["nan", "zeros"])
def test_degenerate_frame_gets_zero_weight_and_finite_gradients(bad):
    surfaces, poses, masks, fwd, bwd, fm, bm = _flow_inputs(frames=3)
    broken = surfaces.clone()
    broken[0, 2] = float("nan") if bad == "nan" else 0.0  # row 0, last frame degenerate
    broken.requires_grad_(True)
    loss = flow_3d_loss(broken, poses, masks, fwd, bwd, fm, bm)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(broken.grad).all()
    assert (broken.grad[0, 2] == 0).all()
    # equals the loss without row 0's pair (1, 2): row 0 truncated to frames 0-1 + row 1 whole, pooled
    num = den = 0.0
    for rows, frames in ((slice(0, 1), 2), (slice(1, 2), 3)):
        args = [a[rows, :frames] if a.ndim >= 2 else a for a in (surfaces, poses, masks)]
        flows = [a[rows, : frames - 1] for a in (fwd, bwd, fm, bm)]
        value = flow_3d_loss(*args, *flows)
        weight = 2 * (frames - 1) * H * W  # all flow-mask weights are 1 and nothing is dropped
        num, den = num + float(value) * weight, den + weight
    assert float(loss.detach()) == pytest.approx(num / den, rel=F64_RTOL)

    tracks = torch.rand(2, 3, 20, 2, dtype=torch.float64) * 0.8 + 0.1
    vis = torch.ones(2, 3, 20, dtype=torch.bool)
    broken.grad = None
    tloss = tracking_3d_loss(broken, poses, masks, tracks, vis)
    tloss.backward()
    assert torch.isfinite(tloss) and torch.isfinite(broken.grad).all()

    prior = surfaces.detach().clone()
    broken.grad = None
    sloss = shape_loss(broken, prior, torch.ones(2, 3, H, W, dtype=torch.float64))
    sloss.backward()
    assert torch.isfinite(sloss) and torch.isfinite(broken.grad).all()


def test_all_weights_zero_gives_zero_not_nan():
    surfaces, poses, masks, fwd, bwd, fm, bm = _flow_inputs()
    assert float(flow_3d_loss(surfaces, poses, masks, fwd, bwd, fm * 0, bm * 0)) == 0.0
    tracks = torch.rand(2, 3, 5, 2, dtype=torch.float64)
    assert float(tracking_3d_loss(surfaces, poses, masks, tracks, torch.zeros(2, 3, 5, dtype=torch.bool))) == 0.0
    assert float(shape_loss(surfaces, surfaces, torch.zeros(2, 3, H, W, dtype=torch.float64))) == 0.0


def test_losses_run_in_float32_under_autocast():
    args32 = _flow_inputs(dtype=torch.float32)
    args16 = [a.to(torch.bfloat16) for a in args32]
    reference = flow_3d_loss(*[a.float() for a in args16])  # float32 on the bf16-rounded values
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = flow_3d_loss(*args16)
        bce = dynamic_area_loss(torch.full((2, 2, H, W), 0.3, dtype=torch.bfloat16), args16[2], args16[4])
    assert got.dtype == torch.float32 and bce.dtype == torch.float32
    assert float(got) == pytest.approx(float(reference), rel=1e-6)


def test_shape_errors_name_the_input():
    surfaces, poses, masks, fwd, bwd, fm, bm = _flow_inputs()
    with pytest.raises(ValueError, match="flows_backward_mask"):
        flow_3d_loss(surfaces, poses, masks, fwd, bwd, fm, bm[:, :1])
    with pytest.raises(ValueError, match="track_visibility"):
        tracking_3d_loss(surfaces, poses, masks, torch.rand(2, 3, 4, 2), torch.ones(2, 3, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="non_flying"):
        shape_loss(surfaces, surfaces, torch.ones(2, 3, H, W + 1))
