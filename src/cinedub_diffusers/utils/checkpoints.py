# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""What every converter shares: reading a checkpoint safely, taking each of its tensors exactly once, loading the
result into a model built on the meta device, and errors that name the argument at fault."""

from __future__ import annotations

import argparse
import collections
import os
import pathlib
import pickle
import re
import zipfile
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch.torch_version import TorchVersion

# The converters' arguments an error can name. `{name}` in a message stands for one of them: the library shows it
# as `name` (the argument of `convert()` and friends), a command line as its flag (`--name`, dashes for `_`).
ARGUMENTS = (
    "checkpoint",
    "model_config",
    "output",
    "overwrite",
    "use_ema",
    "dtype",
    "text_encoder",
    "audio_text_encoder",
    "image_encoder",
    "video_encoder",
    "image_size",
)
_PLACEHOLDER = re.compile(r"\{(" + "|".join(ARGUMENTS) + r")\}")

# Converted folders are written in shards of at most this size: saving holds one shard's bytes at a time.
MAX_SHARD_SIZE = "1GB"

# Types a Lightning checkpoint legitimately holds besides tensors and builtins (rebuilt without running code).
_CHECKPOINT_TYPES = [collections.defaultdict, argparse.Namespace, pathlib.PosixPath, pathlib.WindowsPath, TorchVersion]


class ConversionError(ValueError):
    """The checkpoint or config cannot be converted; the message says what and how to fix it.

    `argument` prefixes the message with the argument at fault; a message may also name arguments inline as
    `{name}` (see `ARGUMENTS`). `str(error)` names them as the library does, `error.naming(flag)` as a front end does.
    """

    def __init__(self, message: str, argument: str | None = None):
        self.template = message if argument is None else f"{{{argument}}}: {message}"
        super().__init__(self.naming(str))

    def naming(self, name: Callable[[str], str]) -> str:
        """The message with each argument shown as `name(argument)`."""
        return _PLACEHOLDER.sub(lambda match: name(match.group(1)), self.template)

    def about(self, argument: str) -> ConversionError:
        """This error, attributed to `argument` unless it names an argument already."""
        return self if _PLACEHOLDER.search(self.template) else ConversionError(self.template, argument)


def load_checkpoint(path: str | os.PathLike, argument: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Read the raw state dict of a Lightning `.ckpt` (without executing pickled code) or a `.safetensors` file."""
    path = Path(path)
    if not path.is_file():
        raise ConversionError(f"no such file: {path}", argument)
    if path.suffix == ".safetensors":
        return load_file(str(path))
    try:
        with torch.serialization.safe_globals(_CHECKPOINT_TYPES):
            checkpoint = _torch_load(path)
    except pickle.UnpicklingError as error:
        raise ConversionError(
            f"refusing to load {path}: it holds pickled objects that would run code when loaded "
            f"({str(error).splitlines()[0]}). Only tensors and plain data are accepted; if you trust the file, "
            "re-save its state_dict as .safetensors and convert that.",
            argument,
        ) from None
    except (RuntimeError, EOFError) as error:
        raise ConversionError(f"{path} is not a PyTorch checkpoint ({error})", argument) from None
    state_dict = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state_dict, dict):
        raise ConversionError(f"{path} holds no state dict", argument)
    return state_dict


def _torch_load(path: Path):
    """`torch.load(weights_only=True)`, memory-mapped where the format allows (a zip checkpoint, what torch.save has
    written since 1.6): a tensor's bytes are read only when used, so the tower not converted (EMA or training) is
    never read and the tensors converted are read as they are written."""
    if zipfile.is_zipfile(path):
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    return torch.load(path, map_location="cpu", weights_only=True)  # the legacy tar / pickle format


class _Source:
    """The (unwrapped) checkpoint; every tensor must be taken exactly once, which `check_consumed` verifies."""

    def __init__(self, state_dict: dict[str, torch.Tensor]):
        self.state_dict = dict(state_dict)
        self.missing: list[str] = []

    def take(self, key: str) -> torch.Tensor | None:
        """Remove and return a tensor; a key that is not there is recorded as missing (None)."""
        if key not in self.state_dict:
            self.missing.append(key)
            return None
        return self.state_dict.pop(key)

    def into(self, component: str) -> _Target:
        """An empty state dict for `component`, filled from this checkpoint."""
        return _Target(self, component)

    def check_consumed(self, layout: str) -> None:
        """Fail with the names of the keys the layout expected but did not find, and of those left over."""
        unexpected = sorted(self.state_dict)
        if self.missing or unexpected:
            raise ConversionError(
                f"the checkpoint does not match the {layout} layout:\n"
                f"  missing keys ({len(self.missing)}): {self.missing}\n"
                f"  unexpected keys ({len(unexpected)}): {unexpected}"
            )

    def check_zero(self, key: str) -> None:
        """Consume a buffer that our model has no place for because it is always zero (LayerNorm beta)."""
        tensor = self.take(key)
        if tensor is not None and not tensor.is_meta and torch.count_nonzero(tensor):
            raise ConversionError(f"{key} is not all zero; this LayerNorm bias cannot be represented")

    def check_equal(self, key: str, expected: torch.Tensor) -> None:
        """Consume a buffer our model computes itself, after checking that it holds that value."""
        tensor = self.take(key)
        if tensor is None:
            return
        if tensor.shape != expected.shape or (not tensor.is_meta and not torch.allclose(tensor.float(), expected)):
            raise ConversionError(f"{key} differs from the value the model computes (shape {tuple(tensor.shape)})")


class _Target:
    """The converted state dict of one component; each tensor remembers the checkpoint tensor it came from."""

    def __init__(self, source: _Source, component: str):
        self.source, self.component = source, component
        self.tensors: dict[str, torch.Tensor] = {}
        self.origin: dict[str, tuple[str, list[int]]] = {}  # new key -> (checkpoint key, its shape)

    def move(self, src: str, dst: str, fn: Callable[[torch.Tensor], torch.Tensor] = lambda t: t) -> None:
        tensor = self.source.take(src)
        if tensor is not None:
            self.tensors[dst] = fn(tensor)
            self.origin[dst] = (src, list(tensor.shape))

    def split(self, src: str, dsts: list[str]) -> None:
        """Split a fused projection by rows into equal parts (`to_qkv` -> q, k, v; `to_kv` -> k, v)."""
        tensor = self.source.take(src)
        if tensor is not None:
            for dst, part in zip(dsts, tensor.chunk(len(dsts), dim=0)):
                self.tensors[dst] = part  # a view (row blocks are contiguous): no copy of the checkpoint's bytes
                self.origin[dst] = (src, list(tensor.shape))

    def load_into(self, model: torch.nn.Module, mismatch: str = "the checkpoint's tensors disagree in size") -> None:
        """Assign the tensors to `model` (built on the meta device). A shape the model does not take fails with
        `mismatch` and the checkpoint key it came from; a tensor the model needs and did not get, with its name."""
        expected = model.state_dict()
        for key, tensor in self.tensors.items():
            if key in expected and expected[key].shape != tensor.shape:
                source, source_shape = self.origin[key]
                raise ConversionError(
                    f"{mismatch}: {source} has shape {source_shape} in the checkpoint, "
                    f"giving {self.component}.{key} shape {list(tensor.shape)}, but the config expects "
                    f"{list(expected[key].shape)}"
                )
        missing = sorted(set(expected) - set(self.tensors))
        if missing:  # a config with more layers than the checkpoint
            raise ConversionError(f"the checkpoint lacks tensors the config needs for {self.component}: {missing}")
        model.load_state_dict(self.tensors, strict=True, assign=True)
