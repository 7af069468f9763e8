"""The adapter contract suite (hvd_adapters.testing.AdapterContract, docs/ARCHITECTURE.md "The
adapter contract") over every registered adapter, built-in or plug-in, and the members families name
with `contract_arguments()` (e.g. `lerobot:diffusion`, `lerobot:pi0`). An adapter opts in by
registering under the entry-point group `hvd_adapters.backbones` and building a small network from
the options {"preset": "tiny"}; `-k NAME` selects one.

A plug-in in its own repository runs the same checks without this file (docs/PLUGINS.md):
`class TestMine(AdapterContract): adapter = "mine"`.
"""

from __future__ import annotations

import pytest

from hvd_adapters.testing import AdapterContract, contract_adapters


class TestAdapterContract(AdapterContract):
    @pytest.fixture(scope="class", params=contract_adapters())
    def adapter_name(self, request) -> str:
        return request.param
