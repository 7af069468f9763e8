"""The adapter contract suite (docs/ARCHITECTURE.md "The adapter contract"), importable, so
that a plug-in in its own repository runs it with pytest (no copy of this repository's tests/
needed):

    # tests/test_contract.py of the plug-in
    from hvd_adapters.testing import AdapterContract


    class TestMlpChunk(AdapterContract):
        adapter = "mlp_chunk"  # the name it registers under `hvd_adapters.backbones`

`pytest tests/` then runs the eight checks over that adapter, built from the options
{"preset": "tiny"} (the class attribute `options` to change them). An adapter declares
`contract_features()` (a classmethod returning DatasetFeatures) when it needs inputs other than
the default state-only 21-dof robot (e.g. images for pi0). This repository's
tests/contract/test_adapter_contract.py runs the same class over every registered adapter
(`contract_adapters()`: built-ins, installed plug-ins and the members families name with
`contract_arguments()`, e.g. `lerobot:diffusion`). Needs pytest (the `test` extra).
"""

from __future__ import annotations

import dataclasses
from importlib.metadata import entry_points
from typing import Any, ClassVar

import pytest
import torch

from hvd_adapters.adapter import (
    DatasetFeatures,
    example_batch,
    get_adapter_class,
    registered_adapters,
)
from hvd_adapters.hierarchy import PRESETS
from hvd_adapters.objectives import per_element_weights, policy_loss


def contract_adapters() -> list[str]:
    """Every adapter the suite runs over here: the registered ones, and the members each family
    (entry-point group `hvd_adapters.families`) names with `contract_arguments()`."""
    return sorted(registered_adapters()) + sorted(
        f"{ep.name}:{argument}" for ep in entry_points(group="hvd_adapters.families")
        for argument in getattr(ep.load(), "contract_arguments", tuple)())


def default_features() -> DatasetFeatures:
    return DatasetFeatures(action_dim=21, state_dim=24, tasks=["insert the pen into the holder"])


def _batch(adapter, features, b=4, seed=0, **kw):
    return example_batch(adapter.spec, features, b, seed=seed, **kw)


class AdapterContract:
    """The contract's checks over one adapter: subclass it as `Test...` with `adapter = NAME`
    (or override the `adapter_name` fixture, parametrised, for several)."""

    adapter: ClassVar[str] = ""
    options: ClassVar[dict[str, Any]] = {"preset": "tiny"}

    @pytest.fixture(scope="class")
    def adapter_name(self) -> str:
        if not self.adapter:
            pytest.fail(f"{type(self).__name__}: set `adapter = NAME`, the registered name of "
                        "the adapter to check (see `hvd-wrap list`)")
        return self.adapter

    @pytest.fixture(scope="class")
    def built(self, adapter_name):
        cls = get_adapter_class(adapter_name)
        features = (cls.contract_features() if hasattr(cls, "contract_features")
                    else default_features())
        torch.manual_seed(0)
        adapter = cls.build(features, dict(self.options))
        return adapter, features

    def test_per_element_loss_shape(self, built):
        adapter, features = built
        loss = adapter.per_element_loss(_batch(adapter, features))
        assert loss.shape == (4, adapter.spec.horizon, adapter.spec.action_dim)
        assert torch.isfinite(loss).all()
        assert (loss >= 0).all()

    def test_unit_weights_reproduce_native_loss(self, built):
        adapter, features = built
        adapter.train()
        batch = _batch(adapter, features)
        torch.manual_seed(123)
        elements = adapter.per_element_loss(batch)
        ones = torch.ones_like(elements)
        reduced, _, _ = policy_loss(elements, ones, torch.zeros(4, dtype=torch.bool), beta=0.0,
                                    element_mask=adapter.loss_mask(batch))
        torch.manual_seed(123)
        native = adapter.native_loss(batch)
        assert reduced.item() == pytest.approx(native.item(), rel=1e-6, abs=1e-6)

    def test_zero_weight_on_a_level_gives_it_zero_gradient(self, built):
        adapter, features = built
        if adapter.spec.action_dim != 21:
            pytest.skip("the 21-dof preset applies to 21-dim actions only")
        hierarchy = PRESETS["r1_21dof"]
        level_of_dim = hierarchy.level_of_dim(21)
        batch = _batch(adapter, features)
        torch.manual_seed(7)
        elements = adapter.per_element_loss(batch)
        weights = torch.ones(4, hierarchy.num_levels)
        weights[:, 1] = 0.0  # torso
        w = per_element_weights(weights, level_of_dim, adapter.spec.horizon)
        loss, _, _ = policy_loss(elements, w, torch.zeros(4, dtype=torch.bool), beta=0.0)
        torso = list(hierarchy.levels[1].dims)
        grad = torch.autograd.grad(loss, elements, retain_graph=True)[0]
        assert torch.count_nonzero(grad[:, :, torso]) == 0
        others = [d for d in range(21) if d not in torso]
        assert torch.count_nonzero(grad[:, :, others]) > 0
        params = [p for p in adapter.trainable_parameters()]
        param_grads = torch.autograd.grad(loss, params, allow_unused=True)
        assert any(g is not None and torch.count_nonzero(g) > 0 for g in param_grads)

    def test_sample_actions_shape_and_finite(self, built):
        adapter, features = built
        adapter.eval()
        obs = _batch(adapter, features, b=3, with_actions=False)
        actions = adapter.sample_actions(obs)
        assert actions.shape == (3, adapter.spec.n_action_steps, adapter.spec.action_dim)
        assert torch.isfinite(actions).all()
        adapter.train()

    def test_save_load_round_trip_gives_identical_outputs(self, built, tmp_path):
        adapter, features = built
        adapter.save_pretrained(tmp_path / "ckpt")
        restored = type(adapter).from_pretrained(tmp_path / "ckpt")
        adapter.eval()
        restored.eval()
        obs = _batch(adapter, features, b=2, with_actions=False, seed=3)
        torch.manual_seed(5)
        a = adapter.sample_actions(obs)
        torch.manual_seed(5)
        b = restored.sample_actions(obs)
        assert torch.equal(a, b)
        batch = _batch(adapter, features, seed=4)
        torch.manual_seed(9)
        la = adapter.per_element_loss(batch)
        torch.manual_seed(9)
        lb = restored.per_element_loss(batch)
        assert torch.allclose(la, lb, atol=1e-6)
        adapter.train()

    def test_trainable_parameters_are_the_ones_that_learn(self, built):
        adapter, features = built
        trainable = list(adapter.trainable_parameters())
        assert trainable, "an adapter must train something"
        assert all(p.requires_grad for p in trainable)
        batch = _batch(adapter, features)
        adapter.per_element_loss(batch).mean().backward()
        assert any(p.grad is not None and torch.count_nonzero(p.grad) > 0 for p in trainable)
        ids = {id(p) for p in trainable}
        frozen_with_grad = [n for n, p in adapter.named_parameters()
                            if id(p) not in ids and p.grad is not None]
        assert not frozen_with_grad, (
            f"parameters outside trainable_parameters() got gradients: {frozen_with_grad[:3]}"
        )
        adapter.zero_grad(set_to_none=True)

    @pytest.fixture(scope="class")
    def conditioned(self, adapter_name):
        """The adapter built to take 3 advantage indicators (method conditioned)."""
        cls = get_adapter_class(adapter_name)
        if not cls.accepts_condition:
            pytest.skip(f"{adapter_name} takes no advantage indicators (accepts_condition); "
                        "method conditioned refuses it")
        features = (cls.contract_features() if hasattr(cls, "contract_features")
                    else default_features())
        features = dataclasses.replace(features, condition_dim=3)
        torch.manual_seed(0)
        return cls.build(features, dict(self.options)), features

    def test_condition_reaches_the_policy_and_guidance_at_1_is_the_conditioned_sample(
            self, conditioned, tmp_path):
        adapter, features = conditioned
        batch = _batch(adapter, features)
        loss = adapter.per_element_loss(batch)
        assert loss.shape == (4, adapter.spec.horizon, adapter.spec.action_dim)
        assert torch.isfinite(loss).all()
        adapter.eval()
        obs = _batch(adapter, features, b=2, with_actions=False, seed=3)
        positive = {**obs, "condition": torch.ones(2, 3)}
        negative = {**obs, "condition": -torch.ones(2, 3)}
        samples = {}
        for name, given in (("positive", positive), ("negative", negative)):
            torch.manual_seed(5)
            samples[name] = adapter.sample_actions(given)
        assert torch.isfinite(samples["positive"]).all()
        assert not torch.equal(samples["positive"], samples["negative"])
        torch.manual_seed(5)
        assert torch.equal(adapter.guided_sample_actions(positive, 1.0), samples["positive"])
        if adapter.supports_condition_guidance:
            torch.manual_seed(5)
            guided = adapter.guided_sample_actions(positive, 2.0)
            assert torch.isfinite(guided).all()
            assert not torch.equal(guided, samples["positive"])
        adapter.save_pretrained(tmp_path / "ckpt")
        restored = type(adapter).from_pretrained(tmp_path / "ckpt")
        restored.eval()
        assert restored.features.condition_dim == 3
        torch.manual_seed(5)
        assert torch.equal(restored.sample_actions(positive), samples["positive"])
        adapter.train()

    def test_critic_chunk_is_the_window_the_sample_trains(self, built):
        """Method item 1 (docs/ARCHITECTURE.md): a policy sample's weight is the advantage of
        the actions it learns. With k = the backbone's horizon, the critic chunk read for sample
        h holds the actions of h's training window; only a truncated episode's last action (no
        state after it, so no critic chunk can hold it) may be missing."""
        from hvd_adapters.data.normalize import Normalizer
        from hvd_adapters.data.offline import OfflineData
        from hvd_adapters.data.windows import BatchMaker, build_chunk_windows

        adapter, features = built
        spec = adapter.spec
        lengths = torch.tensor([spec.horizon + 5, 3, 2 * spec.horizon])
        n, end = int(lengths.sum()), torch.cumsum(lengths, 0)
        episode = torch.repeat_interleave(torch.arange(3), lengths)
        done = torch.zeros(n, dtype=torch.bool)
        done[end[0] - 1] = True  # episode 0 terminal; 1 and 2 truncated
        data = OfflineData(
            state=torch.zeros(n, spec.state_dim), action=torch.zeros(n, spec.action_dim),
            reward=torch.zeros(n), done=done, episode=episode,
            source=torch.zeros(n, dtype=torch.long),
            task_index=torch.zeros(n, dtype=torch.long), tasks=list(features.tasks),
            episode_start=end - lengths, episode_end=end)
        windows = build_chunk_windows(data, spec.horizon, 1.0)
        batches = BatchMaker(data, Normalizer(modes={}), windows, spec)
        for h in range(n):
            trained = batches.act_rows[h][~batches.act_is_pad[h]].tolist()
            c = batches.critic_rows[h]
            scored = windows.chunk_rows[c][~windows.chunk_is_pad[c]].tolist()
            m = min(len(trained), len(scored))
            assert trained[:m] == scored[:m], (h, trained, scored)
            assert m >= len(trained) - 1, (h, trained, scored)
