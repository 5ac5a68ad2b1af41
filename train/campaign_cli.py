"""``diffren train inverse-campaign``: its arguments (no torch at import; train/inverse_campaign.py runs it)."""
from __future__ import annotations

from pathlib import Path

#: Step counts at which the tuning split is scored (then every ``--eval-every`` steps).
EVAL_STEPS = (250, 500, 1000, 1500, 2000, 3000, 4000, 5000, 6000, 8000, 10000)


def add_parser(sub) -> None:
    p = sub.add_parser("inverse-campaign", help="the full-resolution inverse network's resumable training campaign "
                                                "(train/inverse_campaign.py)")
    p.add_argument("--state", required=True, help="campaign directory (resumed when it holds a state)")
    p.add_argument("--data", required=True, help="training clip directory (rendered into as the campaign goes)")
    p.add_argument("--tune", required=True, help="tuning split (clip directory) scored at fixed step counts")
    for f, typ, d in (("data-seed", int, 3000), ("hours", float, 1.0), ("max-steps", int, 10 ** 9),
                      ("threads", int, 1), ("clips", int, 2), ("window", int, 4), ("lr", float, 4e-4),
                      ("render-every", int, 250), ("render-clips", int, 16), ("spp", int, 16), ("aov-spp", int, 8),
                      ("max-train-clips", int, 6000), ("pool-memory-gb", float, 8.0),
                      ("eval-clips", int, 40), ("ckpt-every", int, 250), ("eval-every", int, 2000), ("seed", int, 0)):
        p.add_argument(f"--{f}", type=typ, default=d)
    p.add_argument("--extra-data", default=None, metavar="DIR",
                   help="a second directory of training clips, rendered beforehand (e.g. `diffren synth --kind mixed`, "
                        "the earlier generator's floors and backgrounds), mixed into the windows")
    p.add_argument("--extra-share", type=float, default=0.5,
                   help="share of the training clips drawn from --extra-data (default 0.5)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="the network's forward in training: bfloat16 autocast or float32; auto (default) times "
                        "both on this CPU and keeps bfloat16 where it is at least 1.15x as fast (train/precision.py)")
    p.add_argument("--zoom-p", type=float, default=0.0, metavar="P",
                   help="share of the training windows seen through a longer lens: a central crop of 55-100 %% of "
                        "the frame resampled to its size, the field of view narrowed to match (default 0)")
    p.add_argument("--object-normal-weight", type=float, default=0.0, metavar="W",
                   help="the normals' loss weighs object pixels 1 + W against floor, walls and backdrops (their "
                        "mean weight kept at 1; default 0: all covered pixels alike)")
    p.add_argument("--metallic-weight", type=float, default=None, metavar="W",
                   help="the metallic classification's weight in the total loss (default 0.5, "
                        "train/inverse_campaign.py METALLIC_WEIGHT)")
    p.add_argument("--min-clips", type=int, default=0, metavar="N",
                   help="render until the data directory holds N training clips before taking a step (a lost "
                        "data directory grows back first: a few clips are fitted, not learnt from); default 0")
    p.add_argument("--rollback-to-best", default=None, metavar="WHY",
                   help="make the promoted weights the state's network and EMA (the optimiser state goes; the "
                        "state records the rollback and WHY) and exit")
    p.add_argument("--decay-steps", type=int, default=0, metavar="N",
                   help="a decay branch (run it on a copy of the state): the learning rate falls linearly to 0 "
                        "over N steps from where it starts, the EMA weights are scored at the end, and it stops")
    p.add_argument("--kind", default="v3")
    p.add_argument("--curve-md", default=None, help="also write the learning curve as Markdown here")
    p.add_argument("--no-render", action="store_true", help="render no clips (train on the ones there are and on those a renderer beside it writes)")
    p.add_argument("--no-relight", dest="relight", action="store_false",
                   help="do not score relighting (the tuning split has no relit twins, or to save time)")
    p.add_argument("--eval-at", type=lambda t: tuple(int(x) for x in t.split(",")), default=EVAL_STEPS,
                   help="step counts scored on the tuning split (then every --eval-every); default "
                        + ",".join(map(str, EVAL_STEPS)))
    p.add_argument("--resume-from", default=None, metavar="DIR",
                   help="where --state holds no state yet: start from this committed resume point "
                        "(train/campaigns/inverse: EMA weights + state JSON)")
    p.add_argument("--report-heldout", default=None, metavar="SPLIT",
                   help="score the promoted weights and the shipped bundle on this held-out split, write "
                        "--report-md (default results/inverse_campaign/heldout.md) and exit")
    p.add_argument("--report-md", default="results/inverse_campaign/heldout.md")
    p.add_argument("--export-checkpoint", default=None, metavar="CKPT_DIR",
                   help="write the promoted EMA weights as CKPT_DIR/pixel_inverse.{json,safetensors} (for "
                        "`diffren export`) and exit")
    p.add_argument("--score-shipped", nargs="?", const="", default=None, metavar="BUNDLE",
                   help="score a bundle's default decomposition (the shipped one unless named) on the --tune split, "
                        "write it to STATE/shipped.json (the figure the campaign's network has to beat, shown "
                        "under the learning curve) and exit")
    p.add_argument("--export-resume", default=None, metavar="DIR",
                   help="write the committed resume point (EMA weights + state JSON) to DIR and exit")


def run_cli(args) -> int:
    from .inverse_campaign import (Campaign, CampaignArgs, export_checkpoint, export_resume, report_heldout,
                                  rollback_to_best, write_shipped)

    if args.report_heldout:
        report_heldout(Path(args.state), Path(args.report_heldout), Path(args.report_md), args.threads)
        print(Path(args.report_md).read_text())
        return 0
    if args.export_checkpoint:
        print(export_checkpoint(Path(args.state), Path(args.export_checkpoint)))
        return 0
    if args.rollback_to_best is not None:
        st = rollback_to_best(Path(args.state), args.rollback_to_best)
        print(f"{args.state}: the network and EMA are step {st['best']['step']}'s again (at step {st['step']})")
        return 0
    if args.score_shipped is not None:
        print(write_shipped(Path(args.state), Path(args.tune), args.score_shipped or None, args.threads))
        return 0
    if args.export_resume:
        print(export_resume(Path(args.state), Path(args.export_resume)))
        return 0
    a = CampaignArgs(**{k: v for k, v in vars(args).items()  # None: the dataclass's default
                        if k in CampaignArgs.__dataclass_fields__ and v is not None})
    Campaign(a).run()
    return 0
