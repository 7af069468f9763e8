"""What each policy-extraction method converges to on a 2-part action with known answers
(DESIGN.md items 5 and 8): which extraction keeps a joint denoiser's samples on the data's
support when the parts' credits disagree.

    .venv/bin/python benchmarks/extraction_toy.py [--steps N] [--seed S] [--samples M]
        [--out benchmarks/results/extraction_toy.json]

Data: two modes, A = (+1, +1) and B = (-1, -1), half the samples each, Gaussian noise 0.1. Part 1
(dim 1) is good in A, part 2 (dim 2) in B: per-part credit delta_1 = +1 in A, -1 in B and
delta_2 = -1 in A, +1 in B, so the whole-body credit delta_1 + delta_2 is 0 in both modes.
A small MLP denoiser (DDPM, 50 steps, eps-prediction; input the noisy action, a sinusoidal
timestep embedding and, where used, a condition vector) is trained with Adam from the same seed
for every method, then `--samples` actions are drawn:

- uniform: plain BC;
- whole_body: one weight per sample, exp(1.5 (delta_1 + delta_2)) on both dims. It is 1 on every
  sample here, so this is BC again: its weights are checked equal to uniform's and uniform's
  model (which its training would repeat bit for bit) is reused; kept as the row DESIGN.md
  quotes;
- per_dim: the joint denoiser, dim i's loss weighted by exp(1.5 delta_i) (item 5's warning);
- factorised: p(a1) p(a2 | a1), two denoisers (the second conditioned on a clean a1), factor i's
  loss weighted by exp(1.5 delta_i); a1 is sampled first, then a2 given it;
- cond_*: one joint denoiser conditioned on (c1, c2) = (sign delta_1, sign delta_2), both set to
  0 together with probability 0.3 in training (item 8), sampled with (+1, +1) "both good" (a
  combination no sample has), the same with classifier-free guidance w = 2
  (eps = (1 - w) eps(none) + w eps(+1, +1)), with (+1, 0) "part 1 good" (also never seen in
  training: the indicators are only ever dropped together) and, as a control, with (+1, -1),
  the combination mode A holds.

Flat conditioning (one indicator from the whole-body credit, >= 0 positive) is skipped: that
credit is 0 on every sample, so the indicator is +1 everywhere and the model is BC with a
constant input.

Per method: `on_support`, the share of samples within 0.5 (Euclidean) of a data mode; `joined`,
the share within 0.5 of (+1, -1) or (-1, +1), parts joined that never went together in the data
(each corner also on its own); `elsewhere`, the rest (off the support but near no corner: a
sample on the way between parts); and the mean of each dim. The `data` row is the training set's
own. Writes the JSON (config, command, per-method numbers, wall time) and a scatter of each
method's samples beside it (`--out` with .png). About a minute on one CPU thread at the default
2000 steps (four trainings: BC, per-dim, the factorised pair, the conditioned model).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

ALPHA = 1.5  # the advantage temperature of the weights exp(ALPHA * credit)
DIFFUSION_STEPS = 50
DROP_PROB = 0.3  # the conditioned model's indicator dropout (RECAP's ~0.3)
CFG_W = 2.0
NOISE = 0.1
RADIUS = 0.5
CORNERS = {"A(+1,+1)": (1.0, 1.0), "B(-1,-1)": (-1.0, -1.0),
           "(+1,-1)": (1.0, -1.0), "(-1,+1)": (-1.0, 1.0)}
DATA_MODES = ("A(+1,+1)", "B(-1,-1)")
JOINED = ("(+1,-1)", "(-1,+1)")
HIDDEN = 128
TIME_DIM = 16
BATCH = 256
# 3e-3 (with the cosine decay): at 1e-3 2000 steps left per_dim far from its optimum (58 % on
# support, against 97 % after 8000 steps at 1e-3 or 2000 at 3e-3), an artefact of an under-fit
# net that blurs where one mode's posterior hands over to the other.
LR = 3e-3
DATASET_SIZE = 4096
DEFAULT_OUT = "benchmarks/results/extraction_toy.json"


def make_data(seed: int, n: int = DATASET_SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions [n, 2] and per-part credits [n, 2]: the first half mode A, the second mode B."""
    g = torch.Generator().manual_seed(seed)
    mode_a = torch.arange(n) < n // 2
    centre = torch.where(mode_a[:, None], torch.ones(n, 2), -torch.ones(n, 2))
    actions = centre + NOISE * torch.randn(n, 2, generator=g)
    sign = torch.where(mode_a, 1.0, -1.0)
    credit = torch.stack([sign, -sign], dim=1)  # delta_1 = +1 in A; delta_2 = +1 in B
    return actions, credit


def cosine_schedule(steps: int) -> torch.Tensor:
    """alpha_bar_t for t = 0..steps-1 (Nichol & Dhariwal's cosine schedule): with only 50 steps a
    linear beta schedule leaves either too much signal at the last step or too coarse a first.
    Beta is capped at 0.75, not their 0.999: at 50 steps the last beta would be 0.999, and its
    1 / sqrt(1 - beta) = 32 would blow the sampler's first step's eps error up (2x at 0.75;
    alpha_bar there is still ~2e-4, pure noise)."""
    s = 0.008
    x = torch.linspace(0, steps, steps + 1, dtype=torch.float64)
    f = torch.cos((x / steps + s) / (1 + s) * math.pi / 2) ** 2
    alpha_bar = f / f[0]
    betas = (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=0.75)
    return torch.cumprod(1 - betas, 0).float()


def time_embedding(t: torch.Tensor) -> torch.Tensor:
    half = TIME_DIM // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half) / half)
    angle = t.float()[:, None] * freqs[None]
    return torch.cat([angle.sin(), angle.cos()], dim=1)


class Denoiser(nn.Module):
    """eps(x_t, t, cond): an MLP over the noisy action, the timestep embedding and the condition."""

    def __init__(self, action_dim: int, cond_dim: int = 0):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(action_dim + TIME_DIM + cond_dim, HIDDEN), nn.SiLU(),
            nn.Linear(HIDDEN, HIDDEN), nn.SiLU(),
            nn.Linear(HIDDEN, HIDDEN), nn.SiLU(),
            nn.Linear(HIDDEN, action_dim))

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor | None = None):
        parts = [x, time_embedding(t)] + ([] if cond is None else [cond])
        return self.net(torch.cat(parts, dim=1))


def per_element_weights(method: str, credit: torch.Tensor) -> torch.Tensor:
    """[n, 2] loss weights: column i weights dim i (or factor i). Each column is divided by its
    mean over the data so every method's loss has BC's scale (Adam barely cares; the optimum,
    which is what is measured, not at all)."""
    if method == "whole_body":
        w = torch.exp(ALPHA * credit.sum(1, keepdim=True)).expand(-1, 2)
    elif method in ("per_dim", "factorised"):
        w = torch.exp(ALPHA * credit)
    else:
        w = torch.ones_like(credit)
    return w / w.mean(0, keepdim=True)


def train(method: str, actions: torch.Tensor, credit: torch.Tensor, steps: int, seed: int,
          alpha_bar: torch.Tensor) -> list[nn.Module]:
    """The method's denoiser(s): [joint] or, for `factorised`, [p(a1), p(a2 | a1)]."""
    torch.manual_seed(seed)
    if method == "factorised":
        nets = [Denoiser(1), Denoiser(1, cond_dim=1)]
    else:
        nets = [Denoiser(2, cond_dim=2 if method == "conditioned" else 0)]
    params = [p for net in nets for p in net.parameters()]
    opt = torch.optim.Adam(params, lr=LR)
    # Cosine decay to 0: the benchmark measures the loss's optimum, so the last steps should sit
    # on it rather than jitter around it at the full learning rate.
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps))
    weights = per_element_weights(method, credit)
    indicators = torch.sign(credit)
    # One generator per method, seeded alike and drawn in the same order by every method (the
    # dropout draw included), so the methods see the same batches, timesteps and noise.
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, actions.shape[0], (BATCH,), generator=g)
        t = torch.randint(0, DIFFUSION_STEPS, (BATCH,), generator=g)
        eps = torch.randn(BATCH, 2, generator=g)
        keep = (torch.rand(BATCH, 1, generator=g) >= DROP_PROB).float()
        x0, w = actions[idx], weights[idx]
        ab = alpha_bar[t][:, None]
        xt = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
        if method == "factorised":
            l1 = (nets[0](xt[:, :1], t) - eps[:, :1]) ** 2
            # The second factor is conditioned on the clean a1, as a part-by-part decoder is.
            l2 = (nets[1](xt[:, 1:], t, x0[:, :1]) - eps[:, 1:]) ** 2
            loss = (w * torch.cat([l1, l2], dim=1)).mean()
        else:
            cond = indicators[idx] * keep if method == "conditioned" else None
            loss = (w * (nets[0](xt, t, cond) - eps) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return nets


@torch.no_grad()
def ddpm_sample(eps_fn, n: int, dim: int, alpha_bar: torch.Tensor,
                g: torch.Generator) -> torch.Tensor:
    """Ancestral DDPM sampling with the posterior variance, eps_fn(x_t, t) -> eps."""
    alpha_bar_prev = torch.cat([torch.ones(1), alpha_bar[:-1]])
    x = torch.randn(n, dim, generator=g)
    for step in reversed(range(DIFFUSION_STEPS)):
        t = torch.full((n,), step, dtype=torch.long)
        ab, ab_prev = alpha_bar[step], alpha_bar_prev[step]
        alpha = ab / ab_prev
        eps = eps_fn(x, t)
        mean = (x - (1 - alpha) / (1 - ab).sqrt() * eps) / alpha.sqrt()
        if step > 0:
            var = (1 - ab_prev) / (1 - ab) * (1 - alpha)
            x = mean + var.sqrt() * torch.randn(n, dim, generator=g)
        else:
            x = mean
    return x


def sample(nets: list[nn.Module], n: int, seed: int, alpha_bar: torch.Tensor,
           cond: tuple[float, float] | None = None, cfg_w: float | None = None) -> np.ndarray:
    g = torch.Generator().manual_seed(seed + 1)
    if len(nets) == 2:  # factorised: a1 from p(a1), then a2 from p(a2 | a1)
        a1 = ddpm_sample(lambda x, t: nets[0](x, t), n, 1, alpha_bar, g)
        a2 = ddpm_sample(lambda x, t: nets[1](x, t, a1), n, 1, alpha_bar, g)
        return torch.cat([a1, a2], dim=1).numpy()
    net = nets[0]
    if cond is None:
        return ddpm_sample(lambda x, t: net(x, t), n, 2, alpha_bar, g).numpy()
    c = torch.tensor(cond).expand(n, 2)
    none = torch.zeros(n, 2)
    if cfg_w is None:
        return ddpm_sample(lambda x, t: net(x, t, c), n, 2, alpha_bar, g).numpy()
    return ddpm_sample(lambda x, t: (1 - cfg_w) * net(x, t, none) + cfg_w * net(x, t, c),
                       n, 2, alpha_bar, g).numpy()


def measure(x: np.ndarray) -> dict:
    """Shares of samples near each corner, on the data's support, joined off it; dim means."""
    near = {k: float((np.linalg.norm(x - np.array(c), axis=1) < RADIUS).mean())
            for k, c in CORNERS.items()}
    on, joined = sum(near[k] for k in DATA_MODES), sum(near[k] for k in JOINED)
    return {"on_support": on, "joined": joined, "elsewhere": 1.0 - on - joined,
            "near": near,
            "mean": [float(v) for v in x.mean(0)]}


# name -> (trained model, sampling condition, guidance weight, what it is)
METHODS = {
    "uniform": ("uniform", None, None, "plain BC"),
    "whole_body": ("whole_body", None, None, "exp(1.5 (delta_1 + delta_2)) per sample (= 1 here)"),
    "per_dim": ("per_dim", None, None, "joint denoiser, dim i weighted exp(1.5 delta_i)"),
    "factorised": ("factorised", None, None, "p(a1) p(a2|a1), factor i weighted exp(1.5 delta_i)"),
    "cond_both_good": ("conditioned", (1.0, 1.0), None, "per-part indicators, sampled (+1, +1)"),
    "cond_both_good_cfg2": ("conditioned", (1.0, 1.0), CFG_W, "(+1, +1) with CFG w = 2"),
    "cond_part1_good": ("conditioned", (1.0, 0.0), None, "sampled (+1, 0): unseen in training"),
    "cond_mode_a": ("conditioned", (1.0, -1.0), None, "control: (+1, -1), mode A's indicators"),
}
JOINT_WEIGHTED = ("uniform", "whole_body", "per_dim")  # one unconditioned joint denoiser each
SKIPPED = {"cond_flat": "whole-body credit is 0 on every sample, so the flat indicator (>= 0 "
                        "positive) is +1 everywhere: BC with a constant input; not trained"}


def simulate(steps: int = 2000, seed: int = 0,
             samples: int = 2000) -> tuple[dict, dict[str, np.ndarray]]:
    """The numbers (as run()) and each method's samples [samples, 2], the data's as `data`."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # training jobs share this machine's two cores; the nets are tiny
    try:
        return _simulate(steps, seed, samples)
    finally:
        torch.set_num_threads(threads)  # the caller's thread count, as it was


def _simulate(steps: int, seed: int, samples: int) -> tuple[dict, dict[str, np.ndarray]]:
    start = time.perf_counter()
    actions, credit = make_data(seed)
    alpha_bar = cosine_schedule(DIFFUSION_STEPS)
    trained: dict[str, list[nn.Module]] = {}
    train_s: dict[str, float | str] = {}
    drawn: dict[str, np.ndarray] = {"data": actions.numpy()}
    results: dict[str, dict] = {"data": {**measure(actions.numpy()),
                                         "what": "the training set itself"}}
    for name, (model, cond, cfg_w, what) in METHODS.items():
        if model not in trained:
            # Same weights, seed, batches and noise: the training would repeat an earlier joint
            # model's bit for bit (whole_body's weights are all 1 here), so reuse that model.
            twin = next((m for m in trained if model in JOINT_WEIGHTED and m in JOINT_WEIGHTED
                         and torch.equal(per_element_weights(m, credit),
                                         per_element_weights(model, credit))), None)
            if twin is not None:
                trained[model], train_s[model] = trained[twin], f"= {twin}"
            else:
                t0 = time.perf_counter()
                trained[model] = train(model, actions, credit, steps, seed, alpha_bar)
                train_s[model] = round(time.perf_counter() - t0, 2)
        drawn[name] = sample(trained[model], samples, seed, alpha_bar, cond, cfg_w)
        results[name] = {**measure(drawn[name]), "what": what, "model": model,
                         "condition": cond, "cfg_w": cfg_w}
    config = {"steps": steps, "seed": seed, "samples": samples, "dataset_size": DATASET_SIZE,
              "noise": NOISE, "alpha": ALPHA, "diffusion_steps": DIFFUSION_STEPS,
              "schedule": "cosine", "drop_prob": DROP_PROB, "radius": RADIUS, "batch": BATCH,
              "lr": LR, "lr_schedule": "cosine to 0", "hidden": HIDDEN, "layers": 4,
              "weights_normalised": "each dim's weights divided by their data mean",
              "threads": torch.get_num_threads()}
    numbers = {"config": config, "methods": results, "skipped": SKIPPED, "train_s": train_s,
               "wall_time_s": round(time.perf_counter() - start, 2)}
    return numbers, drawn


def run(steps: int = 2000, seed: int = 0, samples: int = 2000) -> dict:
    """{config, methods: {name: {on_support, joined, near, mean, ...}}, skipped, train_s,
    wall_time_s}."""
    return simulate(steps, seed, samples)[0]


def plot(drawn: dict[str, np.ndarray], numbers: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(drawn)
    cols = 3
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        x = drawn[name]
        ax.scatter(x[:, 0], x[:, 1], s=2, alpha=0.3, color="tab:blue", rasterized=True)
        for key, (cx, cy) in CORNERS.items():
            on = key in DATA_MODES
            ax.add_patch(plt.Circle((cx, cy), RADIUS, fill=False, lw=1,
                                    ls="-" if on else "--", color="green" if on else "red"))
            ax.plot(cx, cy, "x" if on else "+", color="green" if on else "red", ms=8)
        m = numbers["methods"][name]
        ax.set_title(f"{name}\non {m['on_support']:.0%}  joined {m['joined']:.0%}", fontsize=9)
        ax.set_xlim(-2.2, 2.2)
        ax.set_ylim(-2.2, 2.2)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle("samples per extraction method (green: data modes, red: joined parts; "
                 f"radius {RADIUS})", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--out", default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    # common pulls in the package (a few seconds): only the command line needs it, not run().
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from common import command_line, write_results

    numbers, drawn = simulate(args.steps, args.seed, args.samples)
    out = Path(args.out)
    figure = out.with_suffix(".png")
    plot(drawn, numbers, figure)
    write_results(out, {"command": command_line(), **numbers, "figure": str(figure)})
    print(f"{'method':22s} {'on':>6s} {'joined':>7s} {'(+1,-1)':>8s} {'(-1,+1)':>8s}"
          f" {'mean a1':>8s} {'mean a2':>8s}")
    for name, m in numbers["methods"].items():
        print(f"{name:22s} {m['on_support']:6.1%} {m['joined']:7.1%} {m['near']['(+1,-1)']:8.1%}"
              f" {m['near']['(-1,+1)']:8.1%} {m['mean'][0]:8.3f} {m['mean'][1]:8.3f}")
    print(f"wall time {numbers['wall_time_s']} s; wrote {out} and {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
