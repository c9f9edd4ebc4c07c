"""Fine-tune a menu PPO policy on the rollout teacher's choices (behaviour cloning).

    python -m agents.lookahead --population varied --patients 20 --patient-seed0 2000 \\
        --demos --out DIR_V
    python -m agents.lookahead --population typical --patients 16 --patient-seed0 2000 \\
        --demos --out DIR_T
    python -m agents.imitate --demos DIR_T/demos.npz,DIR_V/demos.npz --out runs/imitate

PPO on this CPU sees a few thousand episodes; the teacher (:mod:`agents.lookahead`)
says at each of its decisions how every menu entry would have ended the episode. The
loss is the cross-entropy of the policy's menu distribution against the soft target
``softmax(-(cd_k - min_k cd_k) / tau)`` over the entries (an entry the teacher could not
take, a repeated fan, gets 0), on the observation before the decision: the teacher's
privileged knowledge becomes a policy on the observation alone ("learning by
cheating", Chen et al., CoRL 2019). A fifth of the demo patients (drawn with ``seed``)
is held out; every ``eval_every`` epochs the held-out regret (the finished CD of the
entry the policy picks minus the teacher's best, mean per decision) is measured and the
parameters with the lowest are kept. Writes ``policy.zip`` with the sidecar of
``--init`` (``actions`` "menu", its env settings) plus the command and the fit, and
``imitate.json``; ``--ship`` copies the policy to ``weights/ppo_sweep.zip`` and records
it in the manifest.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO

from agents.evaluate import POLICY_FILE, policy_meta
from agents.lookahead import DEMO_KEYS
from agents.run_config import opt, parse
from agents.training import save_policy, ship
from envs.core.io import write_json_atomic

#: Sidecar keys that describe the policy trained before the imitation only.
INIT_ONLY = ("num_timesteps", "eval", "eval_patients", "eval_perception", "train_wall_s")
#: A finished CD standing for an entry the teacher could not take.
UNTRIED_CD = 1e6


def load_demos(paths: list[str]) -> dict[str, np.ndarray]:
    """The decisions of the demo files at ``paths``, concatenated.

    Raises:
        ValueError: naming a file without one of :data:`DEMO_KEYS`, or with no decision.
    """
    parts: dict[str, list[np.ndarray]] = {k: [] for k in DEMO_KEYS}
    for p in paths:
        with np.load(p) as f:
            missing = [k for k in DEMO_KEYS if k not in f.files]
            if missing:
                raise ValueError(f"{p} is not a demo file of agents.lookahead --demos "
                                 f"(no {missing})")
            if len(f["action"]) == 0:
                raise ValueError(f"{p} holds no decision")
            for k in DEMO_KEYS:
                parts[k].append(f[k])
    return {k: np.concatenate(v) for k, v in parts.items()}


def soft_targets(tried: np.ndarray, tau: float) -> torch.Tensor:
    """(n, K) target distributions from the (n, K) finished CDs (inf: not tried)."""
    cost = torch.as_tensor(np.where(np.isfinite(tried), tried, UNTRIED_CD), dtype=torch.float32)
    return torch.softmax(-(cost - cost.min(1, keepdim=True).values) / tau, dim=1)


def regret(logits: torch.Tensor, tried: np.ndarray) -> float:
    """Mean over decisions of the finished CD of the entry ``logits`` pick minus the
    best entry's, each capped at 100 (an untried pick counts as :data:`UNTRIED_CD`)."""
    cost = np.where(np.isfinite(tried), tried, UNTRIED_CD)
    pick = logits.argmax(1).numpy()
    return float(np.minimum(cost[np.arange(len(cost)), pick] - cost.min(1), 100.0).mean())


@dataclass
class ImitateConfig:
    demos: str = opt("", "comma-separated demo files (agents.lookahead --demos)")
    init: Path = opt(POLICY_FILE, "menu PPO checkpoint to start from (.zip with sidecar)")
    out: Path = opt(Path("runs/imitate"), "folder of policy.zip, policy.json, imitate.json")
    tau: float = opt(0.3, "temperature of the soft targets (CD units)")
    epochs: int = opt(60, "passes over the training decisions")
    eval_every: int = opt(10, "epochs between held-out evaluations")
    lr: float = opt(3e-4, "Adam learning rate")
    batch: int = opt(32, "decisions per gradient step")
    seed: int = opt(0, "held-out draw and batch order")
    ship: bool = opt(False, "copy the policy to weights/ppo_sweep.zip (+ manifest)")


def _check(cfg: ImitateConfig, parser) -> list[str]:
    paths = [p for p in cfg.demos.split(",") if p]
    if not paths:
        parser.error("--demos: give at least one demo file")
    for p in paths:
        if not Path(p).is_file():
            parser.error(f"--demos: no file at {p}")
    for name in ("tau", "lr"):
        v = getattr(cfg, name)
        if not (np.isfinite(v) and v > 0):
            parser.error(f"--{name} must be positive, got {v}")
    if min(cfg.epochs, cfg.eval_every, cfg.batch) < 1:
        parser.error(f"--epochs, --eval-every and --batch must be >= 1, got {cfg.epochs}, "
                     f"{cfg.eval_every} and {cfg.batch}")
    return paths


def fit(model: PPO, demos: dict[str, np.ndarray], cfg: ImitateConfig) -> dict[str, Any]:
    """Fit ``model``'s policy to ``demos`` in place (module docstring); the report."""
    pol = model.policy
    rng = np.random.default_rng(cfg.seed)
    patients = np.unique(demos["patient"])
    if len(patients) < 2:
        raise ValueError(f"imitation needs demos of at least 2 patients (one held out), "
                         f"got {len(patients)}")
    held = set(rng.choice(patients, size=max(1, len(patients) // 5), replace=False).tolist())
    is_held = np.array([p in held for p in demos["patient"]])
    train, val = np.flatnonzero(~is_held), np.flatnonzero(is_held)
    obs, _ = pol.obs_to_tensor({"maps": demos["maps"], "vector": demos["vector"]})
    target = soft_targets(demos["tried"], cfg.tau)

    def logits(idx: np.ndarray) -> torch.Tensor:
        return pol.get_distribution({k: v[idx] for k, v in obs.items()}).distribution.logits

    def score(idx: np.ndarray) -> dict[str, float]:
        with torch.no_grad():
            lg = logits(idx)
            ce = float(-(target[idx] * torch.log_softmax(lg, 1)).sum(1).mean())
            agree = float((lg.argmax(1).numpy() == demos["action"][idx]).mean())
        return {"cross_entropy": ce, "agreement": agree, "regret": regret(lg, demos["tried"][idx])}

    pol.set_training_mode(False)
    history = [{"epoch": 0, "train": score(train), "held_out": score(val)}]
    best = (history[0]["held_out"]["regret"], 0,
            {k: v.clone() for k, v in pol.state_dict().items()})
    opt_ = torch.optim.Adam(pol.parameters(), lr=cfg.lr)
    for epoch in range(1, cfg.epochs + 1):
        pol.set_training_mode(True)
        order = rng.permutation(train)
        for i in range(0, len(order), cfg.batch):
            b = order[i:i + cfg.batch]
            loss = -(target[b] * torch.log_softmax(logits(b), 1)).sum(1).mean()
            opt_.zero_grad()
            loss.backward()
            opt_.step()
        if epoch % cfg.eval_every == 0 or epoch == cfg.epochs:
            pol.set_training_mode(False)
            history.append({"epoch": epoch, "train": score(train), "held_out": score(val)})
            print(history[-1], flush=True)
            if history[-1]["held_out"]["regret"] < best[0]:
                best = (history[-1]["held_out"]["regret"], epoch,
                        {k: v.clone() for k, v in pol.state_dict().items()})
    pol.load_state_dict(best[2])
    pol.set_training_mode(False)
    return {"decisions": int(len(demos["action"])), "patients": int(len(patients)),
            "held_out_patients": sorted(held), "kept_epoch": best[1],
            "kept_held_out_regret": best[0], "history": history}


def main(argv: list[str] | None = None) -> dict:
    cfg, parser = parse(ImitateConfig, argv, __doc__.split("\n\n")[0])
    paths = _check(cfg, parser)
    try:
        meta = policy_meta(cfg.init)
    except FileNotFoundError as exc:
        parser.error(str(exc))
    if meta.get("actions") != "menu":
        parser.error(f"--init: {cfg.init} is not a menu policy (sidecar 'actions' is "
                     f"{meta.get('actions')!r}); the teacher's choices are menu entries")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    demos = load_demos(paths)
    model = PPO.load(cfg.init, device="cpu")
    n = int(model.action_space.n)
    if demos["tried"].shape[1] != n:
        parser.error(f"the demos have {demos['tried'].shape[1]} menu entries, the policy "
                     f"{n}")
    report = fit(model, demos, cfg)
    command = "python -m agents.imitate " + " ".join(sys.argv[1:] if argv is None else argv)
    report.update(command=command, demos=paths, init=str(cfg.init), tau=cfg.tau,
                  epochs=cfg.epochs, seed=cfg.seed, wall_s=round(time.perf_counter() - t0, 1))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    # the init's own validation figures describe the init, so they move to "init_from"
    kept = {k: v for k, v in meta.items() if k not in INIT_ONLY}
    side = {**kept, "command": command, "imitation": {
        k: report[k] for k in ("demos", "decisions", "patients", "kept_epoch",
                               "kept_held_out_regret", "tau", "epochs", "seed", "wall_s")},
        "init_from": {k: meta.get(k) for k in ("command", *INIT_ONLY)}}
    save_policy(model, out / "policy.zip", side)
    write_json_atomic(out / "imitate.json", report)
    if cfg.ship:
        ship(cfg, out / "policy.zip", {**side, "imitation": {**side["imitation"],
                                                              "history": report["history"]}})
    print(json.dumps({k: report[k] for k in ("decisions", "patients", "kept_epoch",
                                             "kept_held_out_regret", "wall_s")}))
    return report


if __name__ == "__main__":
    main()
