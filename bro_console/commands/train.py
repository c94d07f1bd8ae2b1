"""``bro-console train``: train the attachment classifier ensemble on datagen output (see
:mod:`bro_console.perception.training` for the recipe, split and metrics)."""

from __future__ import annotations

import argparse

from bro_console.cli import SEED, UsageError, integer, option_error, real

HELP = "Train the PointNet attachment-classifier ensemble and report test precision/recall per primitive."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="folder searched recursively for datagen .npz examples")
    parser.add_argument("--out", required=True, help="output folder (weights, metrics.json, training_curve.png, MODEL_CARD.md)")
    parser.add_argument("--preset", default="dev", help="paper (the paper's full recipe) | dev (2-core scale-down, hundreds of scenes) | cpu (20 members, thousands of scenes in ~45 min of one core); default dev")
    parser.add_argument("--members", type=integer(1), help="ensemble size N_e (overrides the preset)")
    parser.add_argument("--epochs", type=integer(1), help="epochs (overrides the preset)")
    parser.add_argument("--lr", type=real(above=0.0), help="Adam learning rate")
    parser.add_argument("--lr-step-epochs", type=integer(1), help="multiply the learning rate by --lr-gamma every this many epochs")
    parser.add_argument("--lr-gamma", type=real(above=0.0), help="learning-rate decay factor (paper 0.1)")
    parser.add_argument("--attached-weight", type=real(above=0.0), help="cross-entropy weight of the attached class (paper 6)")
    parser.add_argument("--batch-size", type=integer(1), help="scenes per step")
    parser.add_argument("--queries-per-scene", type=integer(0), help="query points drawn per scene and step (0: whole grid)")
    parser.add_argument("--seed", type=SEED, help="member j uses seed + j")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    parser.add_argument("--threads", type=integer(1), default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--card-note", default="", help="how the data was made, for the model card's Data section")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import torch

    from bro_console.perception.model_card import write_model_card
    from bro_console.perception.training import PRESETS, load_examples, train, write_outputs

    if args.preset not in PRESETS:
        raise UsageError(f"--preset {args.preset}: unknown preset (choose from {', '.join(PRESETS)})")
    try:
        torch.device(args.device or "cpu")
    except RuntimeError as error:
        raise option_error("--device", args.device, error) from error
    try:
        data = load_examples(args.data)
    except (ValueError, OSError) as error:
        raise option_error("--data", args.data, error) from error
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cfg = PRESETS[args.preset]
    overrides = {"members": args.members, "epochs": args.epochs, "lr": args.lr, "lr_step_epochs": args.lr_step_epochs,
                 "lr_gamma": args.lr_gamma, "attached_weight": args.attached_weight, "batch_size": args.batch_size,
                 "seed": args.seed}
    changes = {k: v for k, v in overrides.items() if v is not None}
    if args.queries_per_scene is not None:
        changes["queries_per_scene"] = args.queries_per_scene or None
    if changes:
        cfg = replace(cfg, **changes, note=cfg.note + f"; overridden on the command line: {changes}")
    result = train(data, cfg, device=args.device, progress=not args.no_progress)
    metrics = write_outputs(result, cfg, args.out, args.preset)
    write_model_card(metrics, f"{args.out}/MODEL_CARD.md", args.card_note)
    print(f"trained {cfg.members} members for {cfg.epochs} epochs in {result.seconds:.0f} s -> {args.out}")
    for prim, ev in result.test.items():
        print(
            f"  test {prim:9s} scenes {ev.scenes:4d}  attached precision {ev.mean_precision:.3f} recall "
            f"{ev.mean_recall:.3f} (ensemble average; paper 0.343 / 0.584)"
        )
    return 0
