"""Evaluation throughput (clips/s of ``hoi-eval``'s model row): batched rollout against one clip at a time, same run.

Run: ``python bench/eval.py [--store S] [--checkpoint CKPT|ZOO_NAME] [--clips N] [--seconds 10] [--device auto]``.
One clip is what ``hoi-eval`` does per clip for the model row: a rollout of SECONDS in the
clip's own scene (``hoi_controller.evaluate.model_run``), posing the generated frames on the
mannequin, the body's penetration of the scene per frame and every metric
(``hoi_controller.evaluate.score``). The baseline evaluates the clips one by one (an engine
per clip); the batched mode puts all clips in one engine, as ``hoi-eval --batch-size N`` does.
Without ``--checkpoint`` it uses ``demo-tiny`` from the zoo (an untrained tiny controller when
the zoo has none); without ``--store`` it builds a small demo store (8 motions, test fraction
0.5) in a temporary folder. Picks CUDA when present.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from hoi_controller.evaluate import eval_clips, model_run, score


def demo_store(folder: Path) -> Path:
    from mob_builder.demo import write_demo_corpus
    from pipeline.ingest import ingest

    write_demo_corpus(folder / "demo", n=8, seed=0)
    ingest(folder / "demo", folder / "mob.zarr", "amass", workers=2, progress=False, test_fraction=0.5)
    return folder / "mob.zarr"


def policy_for(source: str | None, device: str):
    from hoi_controller import zoo
    from hoi_controller.policy import load_policy

    if source is None and "demo-tiny" in zoo.names():
        source = "demo-tiny"
    if source is not None:
        return load_policy(source, device=device)
    from hoi_controller.config import PRESETS
    from hoi_controller.model import Controller
    from hoi_controller.zoo.weights import write_weights

    torch.manual_seed(0)
    path = Path(tempfile.mkdtemp(prefix="mob-eval-bench-")) / "untrained-tiny.safetensors"
    write_weights(path, Controller(PRESETS["tiny"].model).state_dict(), PRESETS["tiny"])
    return load_policy(path, device=device)


def clips_per_second(policy, clips, body, seconds: float, device: str, batch: int) -> float:
    start = time.perf_counter()
    for i in range(0, len(clips), batch):
        part = clips[i:i + batch]
        score(model_run(policy, part, body, seconds, seed=i, device=device), part)
    if device == "cuda":
        torch.cuda.synchronize()
    return len(clips) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path)
    parser.add_argument("--checkpoint")
    parser.add_argument("--split", default="test")
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    from mob_builder.body import load_body_model

    store = args.store or demo_store(Path(tempfile.mkdtemp(prefix="mob-eval-bench-")))
    clips = eval_clips([str(store)], args.split, max_clips=args.clips)
    if not clips:
        raise SystemExit(f"no {args.split} clips in {store}")
    policy = policy_for(args.checkpoint, device)
    body = load_body_model("mannequin")
    clips_per_second(policy, clips[:1], body, 0.5, device, 1)  # warm-up
    one = clips_per_second(policy, clips, body, args.seconds, device, 1)
    batched = clips_per_second(policy, clips, body, args.seconds, device, len(clips))
    print(f"hoi-eval model row, {len(clips)} clips x {args.seconds:g} s, {policy.source}, {device} "
          f"({torch.get_num_threads()} threads)")
    print(f"| mode | clips/s | ratio |\n|---|---|---|\n| one clip at a time (baseline) | {one:.2f} | 1.00 |\n"
          f"| all {len(clips)} clips batched | {batched:.2f} | {batched / one:.2f} |")


if __name__ == "__main__":
    main()
