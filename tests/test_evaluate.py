"""hoi-eval: the GT row is exact on MOB clips; the straight-line baseline reaches open goals and
walks through solid in cramped ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hoi_controller.evaluate import EvalClip, StraightLineWalker, eval_clips, ground_truth, score


@pytest.fixture(scope="module")
def body():
    from mob_builder.body import load_body_model

    return load_body_model("mannequin")


@pytest.fixture(scope="module")
def walker(body):
    return StraightLineWalker(body, seconds=4.0)


def test_gt_row_is_exact_on_mob_clips(demo_store, body):
    clips = eval_clips([str(demo_store)], split="train", max_clips=2)  # the 4-motion store holds no test split
    assert len(clips) == 2 and all(c.joints.shape[0] == 91 for c in clips)
    run = ground_truth(clips, body)
    m = score(run, clips)
    assert m["reached"].all()
    assert np.all(m["dt"] == 0.0) and np.all(run.penetration == 0) and np.all(m["pen"] == 0.0)
    assert np.all(m["erp"] == 0.0)  # a clip against itself
    # the same clips one frame later would be another clip: goals are the last frames
    np.testing.assert_allclose(clips[0].goal, clips[0].joints[-1, [0, 20, 21, 10, 11]])


def walked_clip(walker: StraightLineWalker, scene: np.ndarray, heading: float) -> EvalClip:
    """A 3 s clip recorded from the walker's gait: start at (1, 1), 2 m along ``heading``; the
    scene ``[100, 100, 50]`` at 4 cm from the origin (a 4 m x 4 m x 2 m room)."""
    start = np.array([1.0, 1.0])
    goal = start + 2.0 * np.array([math.cos(heading), math.sin(heading)])
    joints, _ = walker.frames(start, goal)
    reach = int(np.argmin(np.linalg.norm(joints[:, 0, :2] - goal, axis=1)))
    frames = np.repeat(joints[: reach + 1], 3, axis=0)[: 91]  # 30 FPS, held at the end
    frames = np.concatenate([frames, np.repeat(frames[-1:], 91 - len(frames), axis=0)])
    return EvalClip(store="", sequence_id="walk", corpus="constructed", start=0, joints=frames,
                    poses=np.zeros((91, 52, 3), np.float32), trans=np.zeros((91, 3), np.float32),
                    foot_rest=np.array([0.0746, 0.0746, 0.0165, 0.0165]), scene=scene, origin=(0.0, 0.0, 0.0),
                    unit=0.04)


def test_straight_line_reaches_open_goals_and_penetrates_cramped_ones(walker):
    open_room = np.zeros((100, 100, 50), bool)  # free; below the floor z = 0 is outside, hence solid
    cramped = open_room.copy()
    cramped[:, 45:55, :] = True  # a wall across the room at y = 1.8 .. 2.2 m
    heading = math.radians(70)  # towards (1.68, 2.88): through the wall
    clips = [walked_clip(walker, open_room, heading), walked_clip(walker, cramped, heading)]
    run = walker.run(clips)
    m = score(run, clips)
    assert m["reached"][0] and m["dt"][0] < 10.0 and run.penetration[0].max() == 0
    assert run.penetration[1].max() > 200  # the whole body inside the wall for a few steps
    assert m["pen"][1] > 10 * m["pen"][0] + 10
    # it ignores occupancy: the same root path in both rooms
    np.testing.assert_allclose(run.joints[0], run.joints[1])


def test_hoi_eval_writes_the_report_resumes_and_registers(demo_store, tmp_path, monkeypatch):
    import json

    import torch
    from typer.testing import CliRunner

    from hoi_controller import zoo
    from hoi_controller.cli_eval import app
    from hoi_controller.config import PRESETS
    from hoi_controller.model import Controller
    from hoi_controller.policy import file_sha256
    from hoi_controller.zoo.weights import write_weights

    torch.manual_seed(0)  # an untrained tiny controller: the plumbing, not the figures
    weights = write_weights(tmp_path / "tiny.safetensors", Controller(PRESETS["tiny"].model).state_dict(),
                            PRESETS["tiny"])
    out = tmp_path / "report"
    args = ["--checkpoint", str(weights), "--shards", str(demo_store), "--split", "train", "--clips", "2",
            "--seconds", "1", "--batch-size", "1", "--methods", "gt,model", "--no-plots", "--no-progress",
            "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads((out / "metrics.json").read_text())
    assert report["checkpoint"]["sha256"] == file_sha256(weights)
    assert report["clips"] == 2 and set(report["rows"]) == {"gt", "model"}
    assert len(report["per_clip"]["model"]) == 2 and report["stores"][0]["content_hash"]
    assert "| GT | 100.00 | 0.00 |" in (out / "table.md").read_text()
    batches = sorted((out / "batches").rglob("batch-*.json"))
    assert len(batches) == 4  # 2 batches of each of 2 rows
    stamps = [b.stat().st_mtime_ns for b in batches]
    again = CliRunner().invoke(app, args)  # resumed: every batch is already there
    assert again.exit_code == 0 and [b.stat().st_mtime_ns for b in batches] == stamps
    assert json.loads((out / "metrics.json").read_text())["rows"] == report["rows"]

    registry = tmp_path / "zoo" / "registry.json"
    monkeypatch.setenv("HOI_ZOO_REGISTRY", str(registry))
    item = zoo.register(weights, out, "plumbing")
    assert item["metrics"] == report["rows"] and item["eval"]["checkpoint_sha256"] == file_sha256(weights)

    refused = CliRunner().invoke(app, ["--checkpoint", str(tmp_path / "none.pt"), "--shards", str(demo_store)])
    assert refused.exit_code == 2 and "none.pt" in refused.output


def test_revolving_door_run_reports_passage_and_collisions(body):
    from hoi_controller.evaluate import dynamic_eval
    from hoi_controller.policy import load_policy

    result = dynamic_eval(load_policy("demo-tiny"), "revolving-door", agents=2, seconds=0.5, body=body)
    assert result["seconds"] == pytest.approx(0.5) and result["agents"] == 2 and result["unit"] == 0.04
    # 3 m before the door's axis, nobody gets 1.8 m past it in half a second
    assert result["pass_rate"] == 0.0 and result["time_to_pass"] is None
    assert all(0 <= a["collision_steps"] <= 6 for a in result["per_agent"])
    assert result["collisions_per_s"] <= 2 * 3 / 0.5 / 2  # at most one onset every other step


# --- baselines: other checkpoints as rows of their own ------------------------------------------


def untrained_weights(path, **model):
    """An untrained tiny controller (seeded) as a weights file; ``model`` overrides its config."""
    import torch

    from hoi_controller.config import load_config
    from hoi_controller.model import Controller
    from hoi_controller.zoo.weights import write_weights

    config = load_config(None, [f"model.{k}={str(v).lower()}" for k, v in model.items()], preset="tiny")
    torch.manual_seed(0)
    return write_weights(path, Controller(config.model).state_dict(), config)


def eval_args(out, store, *extra):
    """hoi-eval on 2 train clips of ``store`` in one batch, 1 s each (flags given later win)."""
    return ["--shards", str(store), "--split", "train", "--clips", "2", "--seconds", "1", "--batch-size", "2",
            "--no-plots", "--no-progress", "--out", str(out), *extra]


def test_baseline_rows_roll_out_like_the_model_and_resume_per_row(demo_store, tiny_checkpoint, tmp_path):
    import json

    from typer.testing import CliRunner

    from hoi_controller.cli_eval import app
    from hoi_controller.policy import file_sha256

    other = untrained_weights(tmp_path / "other.safetensors")
    out = tmp_path / "report"
    args = eval_args(out, demo_store, "--checkpoint", str(tiny_checkpoint), "--methods", "gt,model",
                     "--baseline", f"same={tiny_checkpoint}", "--baseline", f"w/o FR={other}")
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads((out / "metrics.json").read_text())
    # the paper's order: GT, other baselines, the model, then its ablations
    assert list(report["rows"]) == ["gt", "same", "model", "w/o FR"] == list(report["per_clip"])
    assert report["baselines"]["same"]["sha256"] == file_sha256(tiny_checkpoint) == report["checkpoint"]["sha256"]
    assert report["baselines"]["w/o FR"] == {"source": str(other), "sha256": file_sha256(other), "ablation": None}
    # the same checkpoint, rolled out again on its own: the same clips and seeds give the same figures
    assert report["per_clip"]["same"] == report["per_clip"]["model"] and len(report["per_clip"]["same"]) == 2
    assert report["per_clip"]["w/o FR"] != report["per_clip"]["model"]
    assert [r["clip"] for r in report["per_clip"]["w/o FR"]] == [r["clip"] for r in report["per_clip"]["model"]]
    table = (out / "table.md").read_text()
    assert "| same |" in table and "| w/o FR |" in table and f"w/o FR: {other}" in table
    rows = {p.name.split("-")[0]: p for p in next((out / "batches").iterdir()).iterdir()}
    assert len(rows) == 4 and all(len(list(p.glob("batch-*.json"))) == 1 for p in rows.values())
    kept = {p: p.stat().st_mtime_ns for p in (out / "batches").rglob("batch-*.json")}

    # label 'same' now names the other checkpoint: its row is rolled out afresh (not the model's
    # batches, not its own old ones); the model's and GT's batches are kept
    again = CliRunner().invoke(app, eval_args(out, demo_store, "--checkpoint", str(tiny_checkpoint),
                                              "--methods", "gt,model", "--baseline", f"same={other}"))
    assert again.exit_code == 0, again.output
    second = json.loads((out / "metrics.json").read_text())
    assert list(second["rows"]) == ["gt", "same", "model"]
    assert second["per_clip"]["same"] == report["per_clip"]["w/o FR"]
    assert second["per_clip"]["model"] == report["per_clip"]["model"]
    unchanged = [p for p, t in kept.items() if p.stat().st_mtime_ns == t]
    assert len(unchanged) == len(kept) and len(list((out / "batches").rglob("batch-*.json"))) == len(kept) + 1


def test_int8_precision_is_recorded_and_keeps_its_batches_apart(demo_store, tiny_checkpoint, tmp_path):
    import json

    from typer.testing import CliRunner

    from hoi_controller.cli_eval import app

    out = tmp_path / "report"
    runs = {}
    for precision in ("float32", "int8"):
        result = CliRunner().invoke(app, eval_args(out, demo_store, "--checkpoint", str(tiny_checkpoint),
                                                   "--methods", "model", "--precision", precision))
        assert result.exit_code == 0, result.output
        runs[precision] = json.loads((out / "metrics.json").read_text())
    assert runs["float32"]["precision"] == "float32" and runs["int8"]["precision"] == "int8"
    assert "Checkpoints run in int8." in (out / "table.md").read_text()
    # not the float32 batches read back: rolled out anew, in a settings folder of its own
    assert runs["int8"]["per_clip"]["model"] != runs["float32"]["per_clip"]["model"]
    assert len(list((out / "batches").iterdir())) == 2
    bad = CliRunner().invoke(app, eval_args(out, demo_store, "--checkpoint", str(tiny_checkpoint),
                                            "--precision", "fp16"))
    assert bad.exit_code == 2 and "--precision 'fp16': choose from float32, int8" in bad.output


@pytest.mark.parametrize("value, message", [
    ("nolabel", "expected LABEL=CKPT"), ("=x.pt", "expected LABEL=CKPT"), ("lbl=", "expected LABEL=CKPT"),
    ("model=x.pt", "built-in rows"), ("GT=x.pt", "built-in rows"),
    ("a=no-such-zoo-model", "--baseline a=no-such-zoo-model: no-such-zoo-model: no such checkpoint"),
    ("a={text}", "not a readable"), ("a={layout}", "feature layout"),
    ("twice", "given more than once"), ("w/o {{x}}=x.pt", "markup"), ("cost $x$=x.pt", "markup"),
])
def test_bad_baseline_values_are_refused_before_any_work(tmp_path, value, message):
    from safetensors.torch import save_file
    from typer.testing import CliRunner

    from hoi_controller.cli_eval import app
    from hoi_controller.zoo.weights import read_weights

    text = tmp_path / "notes.safetensors"
    text.write_text("not a checkpoint")
    good = untrained_weights(tmp_path / "good.safetensors")
    layout = tmp_path / "layout.safetensors"
    weights = read_weights(good)
    import json

    save_file(weights.state, str(layout), metadata={
        "format": "hoi-controller-weights-1", "config": json.dumps(weights.config.to_dict()),
        "feature_layout_version": "999", "trained": "{}"})
    if value == "twice":
        extra = ["--baseline", f"a={good}", "--baseline", f"a={good}"]
    else:
        extra = ["--baseline", value.format(text=text, layout=layout)]
    out = tmp_path / "report"
    # the store does not exist: a refusal before any work names the baseline, not the store
    result = CliRunner().invoke(app, eval_args(out, tmp_path / "missing.zarr", "--methods", "gt", *extra))
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split()) and "missing.zarr" not in result.output
    assert "Traceback" not in result.output and not out.exists()


def test_zoo_ablations_become_rows_of_their_model(demo_store, tmp_path, monkeypatch):
    import json

    from typer.testing import CliRunner

    from hoi_controller import zoo
    from hoi_controller.cli_eval import app
    from hoi_controller.policy import file_sha256

    registry = tmp_path / "zoo" / "registry.json"
    monkeypatch.setenv("HOI_ZOO_REGISTRY", str(registry))
    main = untrained_weights(tmp_path / "main.safetensors")
    blind = untrained_weights(tmp_path / "blind.safetensors", use_occupancy=False)
    for path, name, marks in ((main, "t-main", {}),
                              (blind, "t-blind", {"ablation_of": "t-main", "ablation": "w/o occupancy"})):
        folder = tmp_path / f"report-{name}"
        folder.mkdir()
        (folder / "metrics.json").write_text(json.dumps({
            "checkpoint": {"source": str(path), "sha256": file_sha256(path)}, "rows": {}, "stores": [], "clips": 0}))
        zoo.register(path, folder, name, **marks)
    assert zoo.ablations_of("t-main") == [("w/o occupancy", "t-blind")]

    out = tmp_path / "report"
    args = eval_args(out, demo_store, "--checkpoint", "t-main", "--methods", "gt,model", "--clips", "1",
                     "--baseline", f"by path={blind}")
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads((out / "metrics.json").read_text())
    assert list(report["rows"]) == ["gt", "by path", "w/o occupancy", "model"]
    assert report["baselines"]["w/o occupancy"]["source"] == "t-blind"
    assert report["baselines"]["w/o occupancy"]["ablation"] == "w/o occupancy"
    # the zoo's row is that checkpoint: the same figures as naming its file
    assert report["per_clip"]["w/o occupancy"] == report["per_clip"]["by path"] != report["per_clip"]["model"]
    assert "| w/o occupancy |" in (out / "table.md").read_text()
    # registered from this report, the model's entry records the rows' checkpoints
    import shutil

    evaluated = shutil.copy(zoo.local_path("t-main"), tmp_path / "evaluated.safetensors")  # the file hoi-eval read
    item = zoo.register(evaluated, out, "t-main")
    assert item["eval"]["baselines"]["w/o occupancy"] == {"source": "t-blind",
                                                        "sha256": file_sha256(zoo.local_path("t-blind"))}
    assert item["metrics"]["w/o occupancy"] == report["rows"]["w/o occupancy"]
    assert zoo.ablations_of("t-main") == [("w/o occupancy", "t-blind")]  # re-registered, still its ablation

    without = CliRunner().invoke(app, eval_args(tmp_path / "plain", demo_store, "--checkpoint", "t-main",
                                                "--methods", "gt,model", "--clips", "1", "--no-ablations"))
    assert without.exit_code == 0, without.output
    assert list(json.loads((tmp_path / "plain" / "metrics.json").read_text())["rows"]) == ["gt", "model"]
