"""Train the shape-completion network: ``python -m completion.train [options]``.

Data: ray-cast pairs of training spines (seeds from 1000), best checkpoint chosen on
validation spines (seeds 900-949); the held-out test seeds 0-99 are never touched.
Loss: ``cd_p(coarse_prior) + cd_p(coarse) + cd_p(fine) + kl_weight * (KL(q||p) + KL(p||N))``
with VRCNet's L1-style Chamfer ``cd_p``. Progress bar (tqdm), TensorBoard scalars and
resumable checkpoints live in ``--run-dir``; the best network is written to ``--out``
(default weights/completion.pt) with a manifest entry.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from completion.dataset import TRAIN_SEED0, VAL_SEEDS, PairDataset, spine_source
from completion.model import (
    WEIGHTS_FILE,
    CompleterConfig,
    ShapeCompleter,
    chamfer_loss,
    loss_terms,
)
from envs.core.io import WEIGHTS_DIR, cache_dir, save_weights, update_manifest


@dataclass
class TrainArgs:
    train_spines: int = 400
    val_spines: int = 20
    views: int = 2
    epochs: int = 40
    batch: int = 16
    lr: float = 3e-4
    kl_weight: float = 1e-3
    truth_points: int = 2048
    seed: int = 0
    threads: int = 2
    max_minutes: float = 0.0
    source: str = "auto"
    run_dir: Path = cache_dir("runs") / "completion"
    out: Path = WEIGHTS_FILE
    fresh: bool = False
    manifest: bool = True
    template_spines: int = 20
    init: Path | None = None


def parse(argv: list[str] | None = None) -> TrainArgs:
    d = TrainArgs()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train-spines", type=int, default=d.train_spines,
                   help="training spines (seeds 1000..1000+N-1)")
    p.add_argument("--val-spines", type=int, default=d.val_spines,
                   help=f"validation spines (seeds from {VAL_SEEDS[0]}, at most {len(VAL_SEEDS)})")
    p.add_argument("--views", type=int, default=d.views, help="random sweeps per spine")
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--batch", type=int, default=d.batch)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--kl-weight", type=float, default=d.kl_weight)
    p.add_argument("--truth-points", type=int, default=d.truth_points,
                   help="truth points per item in the training loss")
    p.add_argument("--seed", type=int, default=d.seed,
                   help="torch seed (init, shuffling, sampling); spines have their own")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads")
    p.add_argument("--max-minutes", type=float, default=d.max_minutes,
                   help="stop after this wall time (0: no limit)")
    p.add_argument("--source", choices=("auto", "anatomy", "toy"), default=d.source)
    p.add_argument("--run-dir", type=Path, default=d.run_dir,
                   help="checkpoints and TensorBoard logs (resumed when present)")
    p.add_argument("--out", type=Path, default=d.out, help="best network for shipping")
    p.add_argument("--fresh", action="store_true", help="ignore an existing run in --run-dir")
    p.add_argument("--template-spines", type=int, default=d.template_spines,
                   help="training spines averaged into the per-level mean shapes")
    p.add_argument("--init", type=Path, default=None,
                   help="start from the tensors of this checkpoint whose names and shapes "
                        "match (a fresh run only)")
    p.add_argument("--no-manifest", dest="manifest", action="store_false")
    a = p.parse_args(argv)
    args = TrainArgs(**vars(a))
    for name in ("train_spines", "val_spines", "views", "epochs", "batch", "threads",
                 "template_spines"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.val_spines > len(VAL_SEEDS):
        raise ValueError(f"--val-spines must be <= {len(VAL_SEEDS)}, got {args.val_spines}")
    if not args.lr > 0 or args.kl_weight < 0:
        raise ValueError(f"bad --lr {args.lr} or --kl-weight {args.kl_weight}")
    return args


def init_from(model: ShapeCompleter, path: Path) -> str:
    """Copy the tensors of checkpoint ``path`` whose names and shapes match ``model``'s
    (the templates excepted); returns a one-line account."""
    if not Path(path).exists():
        raise ValueError(f"--init checkpoint {path} does not exist")
    sd = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    own = model.state_dict()
    take = {k: v.float() for k, v in sd.items()
            if k in own and k != "templates" and own[k].shape == v.shape}
    model.load_state_dict({**own, **take})
    return f"{len(take)} of {len(own)} tensors"


@torch.no_grad()
def validate(model: ShapeCompleter, loader: DataLoader) -> dict[str, float]:
    """Mean paper CD (squared x 1e4) and cd_p of the fine output on ``loader``."""
    model.eval()
    cd, cdp = [], []
    for partial, complete, level, template in loader:
        fine = model(partial, level, template)["fine"]
        cd.append(chamfer_loss(fine, complete, squared=True) * 1e4)
        cdp.append(chamfer_loss(fine, complete))
    model.train()
    return {"cd": float(torch.cat(cd).mean()), "cd_p": float(torch.cat(cdp).mean())}


def _loaders(args: TrainArgs, src: str, train_seeds, val_seeds):
    """``(train_ds, val_ds, train_dl, val_dl, gen)``: the ray-cast pairs, their loaders
    and the generator that shuffles the training loader."""
    train_ds = PairDataset(train_seeds, args.views, src, truth_points=args.truth_points,
                           mirror=True, progress=True)
    val_ds = PairDataset(val_seeds, args.views, src, progress=True)
    gen = torch.Generator().manual_seed(args.seed)
    train_dl = DataLoader(train_ds, batch_size=args.batch, shuffle=True, drop_last=True,
                          generator=gen)
    val_dl = DataLoader(val_ds, batch_size=args.batch)
    return train_ds, val_ds, train_dl, val_dl, gen


def _model_and_optimiser(args: TrainArgs, train_ds: PairDataset, val_ds: PairDataset):
    """``(model, opt, sched)``: the network with its templates (from ``--init`` when
    given), Adam and the cosine learning-rate schedule."""
    model = ShapeCompleter(CompleterConfig())
    model.set_templates(train_ds.mean_shapes(args.template_spines).templates)
    if args.init is not None:
        print(f"initialised from {args.init}: " + init_from(model, args.init), file=sys.stderr)
    for ds in (train_ds, val_ds):
        ds.attach_templates(model)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.epochs,
                                                       eta_min=args.lr * 0.05)
    return model, opt, sched


def _resume(args: TrainArgs, last: Path, model, opt, sched, gen) -> dict:
    """The run's state: from checkpoint ``last`` (model, optimiser, schedule and RNGs
    restored) unless absent or ``--fresh``, else a new one."""
    state = {"epoch": 0, "best_cd": float("inf"), "step": 0, "train_s": 0.0}
    if last.exists() and not args.fresh:
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        state = ck["state"]
        torch.set_rng_state(ck["torch_rng"])
        gen.set_state(ck["loader_rng"])
        print(f"resumed {last} at epoch {state['epoch']}", file=sys.stderr)
    return state


def _train_epoch(args: TrainArgs, model, opt, train_dl, writer, state: dict,
                 t_start: float) -> bool:
    """One pass over ``train_dl`` (``state["step"]`` counts the batches); True when
    ``--max-minutes`` ran out mid-epoch."""
    from tqdm import tqdm  # optional: tqdm progress bar, only when training

    model.train()
    bar = tqdm(train_dl, desc=f"epoch {state['epoch'] + 1}/{args.epochs}", unit="batch")
    for partial, complete, level, template in bar:
        terms = loss_terms(model, partial, complete, level, template, args.kl_weight)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        state["step"] += 1
        for k, v in terms.items():
            writer.add_scalar(f"train/{k}", float(v.detach()), state["step"])
        bar.set_postfix(loss=f"{float(terms['loss'].detach()):.4f}",
                        cd_fine=f"{float(terms['cd_fine'].detach()):.4f}")
        if args.max_minutes and time.perf_counter() - t_start > 60 * args.max_minutes:
            return True
    return False


def _end_epoch(model, opt, sched, gen, val_dl, writer, state: dict, t_start: float,
               last: Path, best_path: Path) -> None:
    """Step the schedule, validate, log, keep the best network and checkpoint the run."""
    sched.step()
    state["epoch"] += 1
    val = validate(model, val_dl)
    for k, v in val.items():
        writer.add_scalar(f"val/{k}", v, state["step"])
    writer.add_scalar("train/lr", opt.param_groups[0]["lr"], state["step"])
    print(f"epoch {state['epoch']}: val CD {val['cd']:.2f} (x1e4), cd_p {val['cd_p']:.4f}",
          file=sys.stderr)
    state["train_s"] = time.perf_counter() - t_start
    if val["cd"] < state["best_cd"]:
        state["best_cd"] = val["cd"]
        state["best_epoch"] = state["epoch"]
        save_weights(model.checkpoint(val=val, epoch=state["epoch"]), best_path)
    save_weights({"model": model.state_dict(), "opt": opt.state_dict(),
                  "sched": sched.state_dict(), "state": state,
                  "torch_rng": torch.get_rng_state(), "loader_rng": gen.get_state()}, last)


def _ship(args: TrainArgs, argv: list[str] | None, src: str, train_seeds, val_seeds,
          state: dict, n_train_pairs: int, best_path: Path) -> dict:
    """Write the best network (half precision, with its provenance) to ``--out`` and
    the manifest; returns the provenance."""
    best = torch.load(best_path, map_location="cpu", weights_only=True)
    best_model = ShapeCompleter.from_checkpoint(best)
    command = "python -m completion.train " + " ".join(shlex.quote(a) for a in
                                                        (sys.argv[1:] if argv is None else argv))
    meta = {
        "command": command.strip(), "source": src, "train_seeds": [train_seeds[0],
                                                                   train_seeds[-1]],
        "val_seeds": [val_seeds[0], val_seeds[-1]], "views": args.views,
        "epochs_run": state["epoch"], "best_epoch": state.get("best_epoch"),
        "train_pairs": n_train_pairs, "train_time_s": round(state["train_s"], 1),
        "threads": args.threads, "seed": args.seed,
        "template_spines": args.template_spines,
        "init": None if args.init is None else str(args.init),
        "params_inference": best_model.n_parameters(),
        "params_total": best_model.n_parameters(inference_only=False),
        "val": best["val"],
    }
    save_weights({**best_model.checkpoint(half=True), "meta": meta}, args.out)
    if args.manifest:
        out = Path(args.out).resolve()
        rel = out.relative_to(WEIGHTS_DIR) if out.is_relative_to(WEIGHTS_DIR) else out
        update_manifest("completion", {"file": str(rel), **meta})
    print(f"best val CD {best['val']['cd']:.2f} at epoch {state.get('best_epoch')}; "
          f"wrote {args.out}", file=sys.stderr)
    return meta


def main(argv: list[str] | None = None) -> dict:
    args = parse(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    from torch.utils.tensorboard import SummaryWriter  # optional: tensorboard, training only

    src = spine_source() if args.source == "auto" else args.source
    train_seeds = range(TRAIN_SEED0, TRAIN_SEED0 + args.train_spines)
    val_seeds = VAL_SEEDS[: args.val_spines]
    train_ds, val_ds, train_dl, val_dl, gen = _loaders(args, src, train_seeds, val_seeds)
    model, opt, sched = _model_and_optimiser(args, train_ds, val_ds)
    args.run_dir.mkdir(parents=True, exist_ok=True)
    last, best_path = args.run_dir / "last.pt", args.run_dir / "best.pt"
    state = _resume(args, last, model, opt, sched, gen)
    writer = SummaryWriter(str(args.run_dir / "tb"))
    t_start = time.perf_counter() - state["train_s"]
    stop = False
    while state["epoch"] < args.epochs and not stop:
        stop = _train_epoch(args, model, opt, train_dl, writer, state, t_start)
        _end_epoch(model, opt, sched, gen, val_dl, writer, state, t_start, last, best_path)
    writer.close()
    return _ship(args, argv, src, train_seeds, val_seeds, state, len(train_ds), best_path)


if __name__ == "__main__":
    main()
