"""Training pieces without Ray: specs, frozen parameters, the optimisation step and its non-finite guard,
gradient clipping, the checkpoint folder (weights, optimizer, RNG) and what a reconstruct spec loads."""

from __future__ import annotations

import math

import pytest
import torch

from egomono4d.losses import batch_from_fields
from egomono4d.model.network import build_model
from egomono4d.training.checkpoint import load_train_checkpoint, save_train_checkpoint
from egomono4d.training.optim import FROZEN_PREFIXES, clip_gradients, freeze_for_training, make_optimizer
from egomono4d.training.step import NonFiniteGuard, NonFiniteLossError, StepOutcome, train_step
from jobs.spec import SpecError
from jobs.train import load_train_spec

REPO_JOBS = __import__("pathlib").Path(__file__).resolve().parents[2] / "jobs"
BASE = {"data": {"shards": ["/x/train-{000..001}.tar"], "labels": "/x/labels"}, "checkpoints": {"storage": "/x/runs"},
        "model": {"preset": "tiny", "init": "random"}}  # fmt: skip


def test_train_spec_defaults_are_the_reference_optimisation():
    spec = load_train_spec(BASE)
    assert (spec.optim.lr, spec.optim.grad_clip, spec.optim.batch_size) == (5e-5, 10.0, 2)
    assert (spec.data.frames, spec.data.max_interval, spec.data.track_grid) == (4, 4, 35)


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"model": {"preset": "tiny", "init": "checkpoint"}}, "model.weights: init='checkpoint' needs a weights file"),
        ({"faults": {"inject_kill_rank": 3, "inject_kill_at_step": 2}}, "inject_kill_rank=3 but there are 1 workers"),
        ({"optim": {"lr": 0}}, "optim.lr"),
        ({"optim": {"stepz": 3}}, "optim.stepz: .*unknown field"),
        ({"data": {"shards": ["/a.tar"], "labels": "/l", "val_shards": ["/b.tar"]}}, "val_labels"),
        ({"name": "bad name!"}, "name"),
        ({"validation": {"best_by": "loss"}}, "validation.best_by"),
        ({"model": {"preset": "tiny", "init": "random", "decoder_checkpoint_frames": 0}},
         "model.decoder_checkpoint_frames"),
    ],
)
def test_train_spec_errors_name_the_field(patch, message):
    with pytest.raises(SpecError, match=message):
        load_train_spec({**BASE, **patch})


def test_relative_paths_resolve_against_the_spec_file(tmp_path):
    import yaml

    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump({"data": {"shards": ["s/a.tar"], "labels": "lab"}, "checkpoints": {"storage": "runs"},
                                    "model": {"preset": "tiny", "init": "random"}}))  # fmt: skip
    spec = load_train_spec(path)
    assert spec.data.shards == [str(tmp_path / "s/a.tar")] and spec.checkpoints.storage == str(tmp_path / "runs")


def test_best_by_a_metric_needs_held_out_clips_with_that_ground_truth(monkeypatch):
    import service.train.loop as loop
    from egomono4d.io import GroundTruth
    from service.train.driver import MissingGroundTruth, check_best_by

    check_best_by(load_train_spec(BASE))  # loss_total: nothing to check
    with pytest.raises(MissingGroundTruth, match="best_by='ate_mm' needs held-out clips"):
        check_best_by(load_train_spec({**BASE, "validation": {"best_by": "ate_mm"}}))

    class Held:  # held-out clips: depth ground truth only
        num_clips = 2

        def ground_truth(self, i):
            return GroundTruth(depth=torch.ones(2, 4, 4).numpy())

    monkeypatch.setattr(loop, "make_training_data", lambda *a, **k: Held())
    data = {**BASE["data"], "val_shards": ["/x/val.tar"], "val_labels": "/x/lv"}
    check_best_by(load_train_spec({**BASE, "data": data, "validation": {"best_by": "abs_rel_pct"}}))
    for by, need in (("ate_mm", "extrinsics"), ("fscore_2.5cm_pct", "depth \\+ extrinsics \\+ intrinsics")):
        with pytest.raises(MissingGroundTruth, match=f"best_by='{by}' needs ground-truth {need}"):
            check_best_by(load_train_spec({**BASE, "data": data, "validation": {"best_by": by}}))


@pytest.fixture(scope="module")
def tiny_batch():
    torch.manual_seed(0)
    b, f, h, w, n = 2, 3, 32, 48, 9
    ys, xs = torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w, indexing="ij")
    depth = 1.0 + 0.3 * xs + 0.1 * torch.rand(b, f, h, w)
    K = torch.tensor([[0.9, 0, 0.5], [0, 1.2, 0.5], [0, 0, 1.0]])
    rays = torch.stack([(xs - 0.5) / 0.9, (ys - 0.5) / 1.2, torch.ones_like(xs)], -1)
    return batch_from_fields({
        "videos": torch.rand(b, f, 3, h, w),
        "flows_forward": 0.01 * torch.randn(b, f - 1, h, w, 2),
        "flows_backward": 0.01 * torch.randn(b, f - 1, h, w, 2),
        "flows_forward_mask": torch.rand(b, f - 1, h, w),
        "flows_backward_mask": torch.rand(b, f - 1, h, w),
        "prior_points": depth[..., None] * rays,
        "non_flying": torch.ones(b, f, h, w),
        "static_masks": (torch.rand(b, f, h, w) > 0.1).float(),
        "track_xy": torch.rand(b, f, n, 2) * 0.8 + 0.1,
        "track_visibility": torch.ones(b, f, n, dtype=torch.bool),
    }), K


def test_every_trainable_parameter_gets_a_gradient_and_the_encoder_none(tiny_batch):
    """What DDP without find_unused_parameters needs; the encoder and camera transformers stay frozen."""
    from egomono4d.losses import losses_on_batch

    batch, _ = tiny_batch
    torch.manual_seed(0)
    model = build_model("tiny").train()
    trainable = set(freeze_for_training(model))
    losses = losses_on_batch(model, batch)
    losses["loss_total"].backward()
    no_grad = [n for n, p in model.named_parameters() if n in trainable and p.grad is None]
    assert no_grad == []
    frozen = [n for n, p in model.named_parameters() if n.startswith(FROZEN_PREFIXES)]
    assert frozen and all(dict(model.named_parameters())[n].grad is None for n in frozen)
    assert any(n.startswith("backbone.unidepth.pixel_decoder.") for n in trainable)


def test_train_step_updates_and_a_nonfinite_step_changes_nothing(tiny_batch):
    from egomono4d.losses import losses_on_batch

    batch, _ = tiny_batch
    torch.manual_seed(0)
    model = build_model("tiny").train()
    freeze_for_training(model)
    opt = make_optimizer(model, 1e-3)
    params = [p for p in model.parameters() if p.requires_grad]
    before = [p.detach().clone() for p in params]
    out = train_step(lambda: losses_on_batch(model, batch), opt, params, 10.0)
    assert out.applied and math.isfinite(out.losses["loss_total"]) and out.grad_norm > 0
    assert any(not torch.equal(a, p) for a, p in zip(before, params))
    after_good = [p.detach().clone() for p in params]
    state = {k: v["exp_avg"].clone() for k, v in enumerate(opt.state.values())}

    def nan_losses():
        losses = losses_on_batch(model, batch)
        losses["loss_total"] = losses["loss_total"] * float("nan")
        return losses

    bad = train_step(nan_losses, opt, params, 10.0)
    assert not bad.applied
    assert all(torch.equal(a, p) for a, p in zip(after_good, params))  # no update
    assert all(torch.equal(state[k], v["exp_avg"]) for k, v in enumerate(opt.state.values()))  # Adam untouched


def test_nonfinite_guard_stops_after_n_in_a_row():
    good, bad = StepOutcome({"loss_total": 1.0}, 1.0, True), StepOutcome({"loss_total": float("nan")}, 0.0, False)
    guard = NonFiniteGuard(3)
    for outcome in (bad, bad, good, bad, bad):
        guard.update(outcome, 0)
    assert guard.total == 4 and guard.in_row == 2
    with pytest.raises(NonFiniteLossError, match=r"3 consecutive steps.*max_nonfinite_in_row=3"):
        guard.update(bad, 17)


def test_clip_gradients_matches_torch_clip_grad_norm():
    torch.manual_seed(1)
    a = [torch.nn.Parameter(torch.randn(5, 3)) for _ in range(3)]
    b = [torch.nn.Parameter(p.detach().clone()) for p in a]
    for pa, pb in zip(a, b):
        g = torch.randn_like(pa) * 20
        pa.grad, pb.grad = g.clone(), g.clone()
    norm = clip_gradients(a, 10.0)
    ref = torch.nn.utils.clip_grad_norm_(b, 10.0)
    assert norm == pytest.approx(float(ref), rel=1e-6)
    for pa, pb in zip(a, b):
        assert torch.allclose(pa.grad, pb.grad, rtol=1e-5, atol=1e-7)


def test_checkpoint_folder_round_trip_and_reconstruct_loading(tmp_path, tiny_batch):
    from egomono4d.losses import losses_on_batch
    from egomono4d.model.loading import load_checkpoint, load_official_state_dict

    batch, _ = tiny_batch
    torch.manual_seed(0)
    model = build_model("tiny").train()
    freeze_for_training(model)
    opt = make_optimizer(model, 1e-3)
    params = [p for p in model.parameters() if p.requires_grad]
    train_step(lambda: losses_on_batch(model, batch), opt, params, 10.0)
    torch.manual_seed(123)
    save_train_checkpoint(tmp_path / "ck", model, opt, {"step": 1, "nonfinite_steps": 0})
    expected_draw = torch.rand(3)
    torch.manual_seed(999)
    fresh = build_model("tiny").train()
    freeze_for_training(fresh)
    fresh_opt = make_optimizer(fresh, 1e-3)
    state = load_train_checkpoint(tmp_path / "ck", fresh, fresh_opt)
    assert state["step"] == 1
    assert torch.equal(torch.rand(3), expected_draw)  # the RNG continues where it was saved
    for (k, v), (k2, v2) in zip(model.state_dict().items(), fresh.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    s1, s2 = opt.state_dict()["state"], fresh_opt.state_dict()["state"]
    assert s1.keys() == s2.keys() and all(torch.equal(s1[i]["exp_avg_sq"], s2[i]["exp_avg_sq"]) for i in s1)
    # what a reconstruct spec's model.checkpoint takes (NetworkPredictor: build_model(preset) + strict load)
    net = build_model("tiny")
    report = load_official_state_dict(net, tmp_path / "ck/model.safetensors")
    assert report.loaded == len(net.state_dict())
    assert torch.equal(load_checkpoint(tmp_path / "ck/model").state_dict()["backbone.dino_projector.0.weight"],
                       model.state_dict()["backbone.dino_projector.0.weight"])  # fmt: skip


@pytest.mark.parametrize("name", ["train-finetune.yaml", "train-tiny-synthetic.yaml"])
def test_ready_train_job_files_validate(name):
    spec = load_train_spec(REPO_JOBS / name)
    assert spec.kind == "train" and spec.checkpoints.storage


@pytest.mark.parametrize("name", ["pseudolabel-synthetic.yaml", "pseudolabel-unidepth.yaml"])
def test_ready_pseudolabel_job_files_validate(name):
    from jobs.pseudolabel import load_pseudolabel_spec

    spec = load_pseudolabel_spec(REPO_JOBS / name)
    assert spec.kind == "pseudolabel" and spec.output.url.startswith("/")


def test_pseudolabel_spec_errors_name_the_field():
    from jobs.pseudolabel import load_pseudolabel_spec

    with pytest.raises(SpecError, match=r"prior\.weights"):
        load_pseudolabel_spec({"inputs": {"shards": ["/a.tar"]}, "output": {"url": "/o"}, "prior": {"source": "unidepth"}})
    with pytest.raises(SpecError, match=r"static\.quantile"):
        load_pseudolabel_spec({"inputs": {"shards": ["/a.tar"]}, "output": {"url": "/o"}, "static": {"quantile": 1.5}})


def test_train_summary_names_the_steps_losses_weights_and_the_next_command():
    from service.train.cmd_train import train_summary_lines

    result = {"metrics": {"step": 8, "loss_total": 2.654, "loss_flow": 1.25, "applied": True, "lr": 1e-4},
              "checkpoint": "/runs/x/checkpoint_000001", "final": "/runs/x/final/model.safetensors"}
    text = "\n".join(train_summary_lines("x", result, "train.yaml"))
    assert text.startswith("egomono4d train x: OK — 8 steps")  # report's step is 1-based already
    assert "loss_flow 1.25" in text and "loss_total 2.654" in text and "lr" not in text
    assert "model.checkpoint=/runs/x/final/model.safetensors" in text and "egomono4d train train.yaml" in text
