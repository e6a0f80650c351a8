"""The private diffusers names the transformer imports, which diffusers 0.42.1 offers no public equivalent for.

Each test fails with a message naming the name, where the transformer uses it and what to look for in the new
diffusers, should a release move or change it.
"""

from __future__ import annotations

import importlib
import inspect

import diffusers
import pytest
import torch

from _helpers import TINY_TRANSFORMER
from cinedub_diffusers import CineDubTransformer1DModel
from cinedub_diffusers.models.transformers.transformer_cinedub import CineDubTransformerBlock


def _private(module: str, name: str, used_for: str):
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as error:
        pytest.fail(
            f"diffusers {diffusers.__version__} has no `{module}.{name}` ({error}); "
            f"models/transformers/transformer_cinedub.py imports it for {used_for}: find where it moved, or the public "
            "API that replaced it, and update the import"
        )


def test_transformer_block_registry_knows_the_cinedub_block():
    used_for = "the block-level caches (FirstBlockCache, MagCache, SeaCache), which find a block's outputs through it"
    registry = _private("diffusers.hooks._helpers", "TransformerBlockRegistry", used_for)
    metadata_class = _private("diffusers.hooks._helpers", "TransformerBlockMetadata", used_for)
    fields = set(inspect.signature(metadata_class).parameters)
    assert {"return_hidden_states_index", "return_encoder_hidden_states_index"} <= fields, (
        f"diffusers {diffusers.__version__}: TransformerBlockMetadata takes {sorted(fields)}, no longer the "
        "return_hidden_states_index / return_encoder_hidden_states_index the CineDub block registers with"
    )
    try:
        metadata = registry.get(CineDubTransformerBlock)
    except ValueError as error:
        pytest.fail(f"diffusers {diffusers.__version__}: TransformerBlockRegistry lost the CineDub block ({error})")
    assert metadata.return_hidden_states_index == 0 and metadata.return_encoder_hidden_states_index is None


def test_is_group_offload_enabled_sees_group_offloading():
    used_for = "prepare_conditions, which leaves the keys / values to group-offloaded blocks"
    is_enabled = _private("diffusers.hooks.group_offloading", "_is_group_offload_enabled", used_for)
    model = CineDubTransformer1DModel.from_config(TINY_TRANSFORMER)
    assert is_enabled(model) is False, f"diffusers {diffusers.__version__}: _is_group_offload_enabled changed"
    model.enable_group_offload(torch.device("cpu"), offload_type="leaf_level")
    assert is_enabled(model) is True, f"diffusers {diffusers.__version__}: _is_group_offload_enabled changed"
