"""What a tiny run of every extraction method the evidence measures trains: the cached
advantages, phase 2's per-level weights (for the methods weighted by the critics) and the final
policy's parameters, each summarised by sums of its values (in float64: the sum, the sum of
squares, and a sum weighted by position, so a permutation shows).

tests/test_extraction.py compares them with tests/fixtures/bit_identity.json, written by
`python tests/bit_identity.py --write` from the code the evidence was measured with, to a
relative 1e-4: on one machine a change of the training code that keeps them keeps every earlier
run's training bit for bit (the sums are equal exactly there); across machines, whose CPUs round
sums of floats in other orders, the last bits differ and the figures agree to about 1e-7, while a
change of what trains (another weight, batch or step) moves them by far more."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "bit_identity.json"
# the methods, each with the settings that made it (the grid's rows pin awr_weights: every
# backbone was weighted per part before it followed the backbone's factorisation); one tiny
# DP run per entry
RUNS = {
    "il_expert": {"method": "il_expert"},
    "il_all": {"method": "il_all"},
    "pct_bc": {"method": "pct_bc"},
    "filtered_bc": {"method": "filtered_bc"},
    "hvd": {"method": "hvd", "awr_weights": "per_part"},
    "hvd_paper": {"method": "hvd", "weighting": "paper", "awr_weights": "per_part"},
    "hvd_uniform": {"method": "hvd", "policy_sampling": "uniform", "awr_weights": "per_part"},
    "hvd_flat": {"method": "hvd", "hierarchy": "flat"},
    "hvd_whole_body": {"method": "hvd", "awr_weights": "whole_body"},
    "conditioned_per_part": {"method": "conditioned", "condition_levels": "per_part"},
    "conditioned_flat": {"method": "conditioned", "condition_levels": "flat"},
}
TINY = {"hierarchy": "r1_21dof", "critic": "tiny", "critic_steps": 20,
        "policy_steps": 12, "critic_batch_size": 16, "policy_batch_size": 8,
        "policy_options": {"preset": "tiny"}, "progress": False, "seed": 3}


def digest(tensors) -> list[float]:
    """[sum, sum of squares, position-weighted sum] of every value of `tensors`, in float64."""
    flat = torch.cat([t.detach().reshape(-1).double().cpu() for t in tensors])
    position = torch.arange(flat.numel(), dtype=torch.float64) % 7 + 1
    return [float(flat.sum()), float((flat * flat).sum()), float((flat * position).sum())]


def run_hashes(data, name: str, extra: dict | None = None) -> dict:
    """One tiny run of RUNS[name] (+ `extra` settings) on `data`: its digests."""
    from hvd_adapters.extraction import get_method, run_level_weights
    from hvd_adapters.wrap import wrap_policy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same sums in the same order on any machine
    try:
        settings = {**TINY, **RUNS[name], **(extra or {})}
        hierarchy = settings.pop("hierarchy")
        critic = settings.pop("critic")
        policy = wrap_policy("dp", hierarchy=hierarchy, critic=critic, **settings)
        policy.fit(data)
        out = {"policy": digest(p for p in policy.adapter.state_dict().values())}
        state = policy.state
        if state.advantages is not None:
            out["advantages"] = digest([state.advantages])
        conditioned = get_method(policy.config.method).condition_dim(policy.config, 1) > 0
        if state.advantages is not None and not conditioned:  # weights from the critics
            out["weights"] = digest([run_level_weights(
                policy.config, state.advantages, state.values,
                policy.adapter.factorises_by_part)[0]])
        return out
    finally:
        torch.set_num_threads(threads)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help=f"write {FIXTURE}")
    args = parser.parse_args()
    import tempfile

    from hvd_adapters.data.offline import load_lerobot_dataset
    from hvd_adapters.data.toy import make_toy_dataset
    with tempfile.TemporaryDirectory() as tmp:
        root = make_toy_dataset(Path(tmp) / "toy", episodes=(6, 3, 6), seed=0)
        data = load_lerobot_dataset(root)
        hashes = {name: run_hashes(data, name) for name in RUNS}
    print(json.dumps(hashes, indent=2))
    if args.write:
        FIXTURE.write_text(json.dumps(hashes, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
