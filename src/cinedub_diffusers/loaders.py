# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""LoRA for `CineDubPipeline`, the diffusers way: `CineDubLoraLoaderMixin` on diffusers' `LoraBaseMixin`.

Built as diffusers' own single-denoiser loaders are (`SanaLoraLoaderMixin`, `SD3LoraLoaderMixin`): adapters live on
the `transformer` (peft), files are diffusers' `pytorch_lora_weights.safetensors` with the peft config in the
safetensors header (so `lora_alpha != r` reloads identically). `set_adapters`, `fuse_lora` / `unfuse_lora`,
`unload_lora_weights`, `disable_lora` / `enable_lora`, `get_active_adapters` and `delete_adapters` are
`LoraBaseMixin`'s; the scale of a call is `pipe(..., attention_kwargs={"scale": s})`.

On top of diffusers this adds what a CineDub speaker adapter needs:

- an error naming the keys of a file that match no module of the transformer (diffusers only warns, or fails deep
  inside peft), and `check_target_modules` for a training script's `--target_modules`;
- the trained meta tokens (`condition_embedder.audio_meta_token` / `transcript_meta_token`), which are whole
  parameters, not low-rank deltas, so LoRA files cannot hold them: `save_lora_weights(..., meta_tokens=...)` writes
  them to `cinedub_meta_tokens.safetensors` beside the adapter, and `load_lora_weights` loads them back when
  present. They belong to the adapter that loaded them (the last one loaded with meta tokens wins):
  `unload_lora_weights`, or `delete_adapters` of that adapter, restores the originals, unless the LoRA was fused
  (then they stay, like the fused weights).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import safetensors.torch
import torch
from diffusers.loaders.lora_base import LORA_WEIGHT_NAME_SAFE, LoraBaseMixin, _fetch_state_dict
from diffusers.utils import logging
from huggingface_hub.constants import HF_HUB_OFFLINE
from huggingface_hub.utils import validate_hf_hub_args

from ._files import is_hub_repo_id, write_atomic

logger = logging.get_logger(__name__)

TRANSFORMER_NAME = "transformer"
META_TOKENS_WEIGHT_NAME = "cinedub_meta_tokens.safetensors"
META_TOKEN_KEYS = ("condition_embedder.audio_meta_token", "condition_embedder.transcript_meta_token")
_HUB_KWARGS = ("cache_dir", "force_download", "proxies", "local_files_only", "token", "revision", "subfolder")


class _class_or_instance_method:
    """`save_lora_weights` works on the class (diffusers' training-script form: layers and metadata passed in) and on
    a pipeline (its transformer's adapter and peft config taken from it)."""

    def __init__(self, func: Callable):
        self.func = func
        functools.update_wrapper(self, func)

    def __get__(self, instance, owner):
        return functools.partial(self.func, owner if instance is None else instance)


def lora_module_name(key: str) -> str:
    """The module a peft LoRA key belongs to: `blocks.0.attn.to_q.lora_A.weight` -> `blocks.0.attn.to_q`."""
    return key.split(".lora_", 1)[0]


def check_target_modules(transformer: torch.nn.Module, target_modules: Iterable[str]) -> list[str]:
    """Raise a ValueError naming each of `target_modules` (peft's suffix match: `to_q`, `self_attn.to_q`, ...) that
    matches no linear layer of `transformer`, with the names that would; returns the list unchanged."""
    target_modules = list(target_modules)
    linear = [name for name, module in transformer.named_modules() if isinstance(module, torch.nn.Linear)]
    unknown = [t for t in target_modules if not any(name == t or name.endswith(f".{t}") for name in linear)]
    if unknown:
        leaves = sorted(
            {
                name.split(".")[-1] if not name.split(".")[-1].isdigit() else ".".join(name.split(".")[-2:])
                for name in linear
            }
        )
        raise ValueError(
            f"target modules {unknown} match no linear layer of {type(transformer).__name__}; "
            f"the attention projections are to_q, to_k, to_v, to_out.0 (all linear layer names: {leaves})"
        )
    return target_modules


def _check_lora_keys(transformer: torch.nn.Module, state_dict: dict[str, torch.Tensor], source: str) -> None:
    """Refuse a LoRA state dict (keys without the `transformer.` prefix) whose keys match no module, or whose
    low-rank matrices do not fit their linear layer."""
    modules = dict(transformer.named_modules())
    unmatched = sorted(key for key in state_dict if lora_module_name(key) not in modules)
    if unmatched:
        shown = ", ".join(unmatched[:8]) + (f" and {len(unmatched) - 8} more" if len(unmatched) > 8 else "")
        raise ValueError(
            f"LoRA {source}: {len(unmatched)} of {len(state_dict)} keys match no module of the transformer: {shown} "
            f"(an adapter for another model, or for a transformer of another configuration)"
        )
    wrong = []
    for key, value in state_dict.items():
        module = modules[lora_module_name(key)]
        module = getattr(module, "base_layer", module)  # a layer that already holds another adapter
        side = "lora_A" if ".lora_A." in key else "lora_B" if ".lora_B." in key else None
        if side is None or value.ndim != 2:
            continue
        if not isinstance(module, torch.nn.Linear):
            wrong.append(f"{key} (not a linear layer)")
        elif value.shape[1 if side == "lora_A" else 0] != (
            module.in_features if side == "lora_A" else module.out_features
        ):
            wrong.append(f"{key} {tuple(value.shape)} for a {module.in_features} -> {module.out_features} layer")
    if wrong:
        shown = ", ".join(wrong[:4]) + (f" and {len(wrong) - 4} more" if len(wrong) > 4 else "")
        raise ValueError(
            f"LoRA {source}: keys that do not fit the transformer's layers: {shown} (an adapter for a "
            "transformer of another configuration)"
        )


def _source_name(pretrained: str | os.PathLike | dict) -> str:
    return "state dict" if isinstance(pretrained, dict) else str(pretrained)


class CineDubLoraLoaderMixin(LoraBaseMixin):
    """Load, save, combine and fuse LoRA adapters of [`CineDubTransformer1DModel`]; mixed into [`CineDubPipeline`]."""

    _lora_loadable_modules = [TRANSFORMER_NAME]
    transformer_name = TRANSFORMER_NAME

    @classmethod
    @validate_hf_hub_args
    def lora_state_dict(cls, pretrained_model_name_or_path_or_dict: str | os.PathLike | dict, **kwargs):
        """The LoRA state dict (keys prefixed `transformer.`) of a local folder, a file, a hub repo id or a dict.

        `weight_name` picks the file in a folder or repo (default: `pytorch_lora_weights.safetensors`, or the one
        `.safetensors` there other than the meta tokens); `return_lora_metadata=True` also returns the peft config
        stored in the file. Hub kwargs (`revision`, `subfolder`, `token`, `cache_dir`, ...) are passed on.
        """
        return_lora_metadata = kwargs.pop("return_lora_metadata", False)
        weight_name = kwargs.pop("weight_name", None)
        use_safetensors = kwargs.pop("use_safetensors", None)
        hub = {name: kwargs.pop(name, None) for name in _HUB_KWARGS}
        hub["force_download"] = bool(hub["force_download"])
        pretrained = pretrained_model_name_or_path_or_dict
        on_hub = not isinstance(pretrained, dict) and is_hub_repo_id(str(pretrained))
        if not isinstance(pretrained, dict):
            pretrained = str(pretrained)
            if not on_hub:
                weight_name = _local_weight_name(Path(pretrained), hub["subfolder"], weight_name)
            elif weight_name is None and (HF_HUB_OFFLINE or hub["local_files_only"]):
                weight_name = LORA_WEIGHT_NAME_SAFE  # offline, diffusers cannot list the repo to guess the name
        try:
            state_dict, metadata = _fetch_state_dict(
                pretrained_model_name_or_path_or_dict=pretrained,
                weight_name=weight_name,
                use_safetensors=True if use_safetensors is None else use_safetensors,
                user_agent={"file_type": "attn_procs_weights", "framework": "pytorch"},
                allow_pickle=use_safetensors is None,
                **hub,
            )
        except OSError as error:
            if not on_hub:
                raise
            offline = " (HF_HUB_OFFLINE is set: only files already in the cache load)" if HF_HUB_OFFLINE else ""
            raise OSError(
                f"LoRA {pretrained}: cannot fetch {weight_name or 'the adapter'} from the hub{offline}: {error}"
            ) from None
        if not any(key.startswith(f"{cls.transformer_name}.") for key in state_dict):
            # a file from `transformer.save_lora_adapter` (no prefix): the pipeline's layout
            state_dict = {f"{cls.transformer_name}.{key}": value for key, value in state_dict.items()}
            if metadata:
                metadata = {f"{cls.transformer_name}.{key}": value for key, value in metadata.items()}
        return (state_dict, metadata) if return_lora_metadata else state_dict

    def load_lora_weights(
        self,
        pretrained_model_name_or_path_or_dict: str | os.PathLike | dict,
        adapter_name: str | None = None,
        hotswap: bool = False,
        **kwargs,
    ) -> None:
        """Add the LoRA of a local folder, a file, a hub repo id or a state dict to the transformer as `adapter_name`
        (default `default_0`, `default_1`, ...), and its meta tokens when saved beside it.

        Several adapters may be loaded; `set_adapters(names, weights)` mixes them. Keys that match no module, or that
        are not LoRA keys, fail with a ValueError naming them, before the transformer is touched.
        `load_meta_tokens=False` leaves the transformer's meta tokens as they are.
        """
        if isinstance(pretrained_model_name_or_path_or_dict, dict):
            pretrained_model_name_or_path_or_dict = dict(pretrained_model_name_or_path_or_dict)
        elif (
            not is_hub_repo_id(str(pretrained_model_name_or_path_or_dict))
            and not Path(pretrained_model_name_or_path_or_dict).exists()
        ):
            raise FileNotFoundError(f"LoRA: no such file or folder: {pretrained_model_name_or_path_or_dict}")
        low_cpu_mem_usage = kwargs.pop("low_cpu_mem_usage", False)
        load_meta_tokens = kwargs.pop("load_meta_tokens", True)
        hub = {name: kwargs.get(name) for name in _HUB_KWARGS}
        state_dict, metadata = self.lora_state_dict(
            pretrained_model_name_or_path_or_dict, return_lora_metadata=True, **kwargs
        )
        source = _source_name(pretrained_model_name_or_path_or_dict)
        not_lora = sorted(key for key in state_dict if "lora" not in key)
        if not_lora:
            hint = (
                " (meta tokens go in a separate file: save_lora_weights(..., meta_tokens=...))"
                if any(key.endswith("meta_token") for key in not_lora)
                else ""
            )
            raise ValueError(
                f"LoRA {source}: not LoRA weights (every key must contain 'lora'): {', '.join(not_lora[:8])}{hint}"
            )
        prefix = f"{self.transformer_name}."
        others = sorted(key for key in state_dict if not key.startswith(prefix))
        if others:
            raise ValueError(
                f"LoRA {source}: CineDub loads LoRA into its transformer only; these keys are for other "
                f"components: {', '.join(others[:8])}"
            )
        transformer = getattr(self, self.transformer_name)
        _check_lora_keys(transformer, {k.removeprefix(prefix): v for k, v in state_dict.items()}, source)
        meta_tokens = None
        if load_meta_tokens and not isinstance(pretrained_model_name_or_path_or_dict, dict):
            meta_tokens = _load_meta_tokens(str(pretrained_model_name_or_path_or_dict), hub)
            if meta_tokens is not None:
                _check_meta_tokens(transformer, meta_tokens, source)
        before = set(getattr(transformer, "peft_config", {}))
        self.load_lora_into_transformer(
            state_dict,
            transformer=transformer,
            adapter_name=adapter_name,
            metadata=metadata,
            _pipeline=self,
            low_cpu_mem_usage=low_cpu_mem_usage,
            hotswap=hotswap,
        )
        if meta_tokens is not None:
            added = set(transformer.peft_config) - before
            self._set_meta_tokens(meta_tokens, adapter_name or next(iter(added), "default"))

    @classmethod
    def load_lora_into_transformer(
        cls,
        state_dict: dict[str, torch.Tensor],
        transformer: torch.nn.Module,
        adapter_name: str | None = None,
        _pipeline=None,
        low_cpu_mem_usage: bool = False,
        hotswap: bool = False,
        metadata: dict | None = None,
    ) -> None:
        """Load the `transformer.`-prefixed LoRA layers of `state_dict` into `transformer` (diffusers' form)."""
        transformer.load_lora_adapter(
            state_dict,
            network_alphas=None,
            adapter_name=adapter_name,
            metadata=metadata,
            _pipeline=_pipeline,
            low_cpu_mem_usage=low_cpu_mem_usage,
            hotswap=hotswap,
        )

    @_class_or_instance_method
    def save_lora_weights(
        self_or_cls,
        save_directory: str | os.PathLike,
        transformer_lora_layers: dict[str, torch.Tensor] | torch.nn.Module | None = None,
        is_main_process: bool = True,
        weight_name: str | None = None,
        save_function: Callable | None = None,
        safe_serialization: bool = True,
        transformer_lora_adapter_metadata: dict | None = None,
        meta_tokens: dict[str, torch.Tensor] | None = None,
        adapter_name: str | None = None,
    ) -> None:
        """Write a LoRA to `save_directory` (`pytorch_lora_weights.safetensors` unless `weight_name`).

        As in diffusers' training scripts, pass `transformer_lora_layers` (`get_peft_model_state_dict(transformer)`)
        and `transformer_lora_adapter_metadata` (its `peft_config[...].to_dict()`, or `_collate_lora_metadata`): the
        metadata is what makes `lora_alpha != r` reload identically. Called on a pipeline without layers, it saves the
        transformer's adapter `adapter_name` (default: the only or first active one) with its config.
        `meta_tokens` ({"condition_embedder.audio_meta_token": tensor, ...}) go to `cinedub_meta_tokens.safetensors`
        beside it; without them a stale meta-tokens file there is removed. Files are renamed into place whole.
        """
        cls = self_or_cls if isinstance(self_or_cls, type) else type(self_or_cls)
        if transformer_lora_layers is None:
            if isinstance(self_or_cls, type):
                raise ValueError("save_lora_weights: pass `transformer_lora_layers` (or call it on a pipeline)")
            transformer_lora_layers, transformer_lora_adapter_metadata = self_or_cls._adapter_to_save(adapter_name)
        elif not transformer_lora_adapter_metadata:
            logger.warning(
                "save_lora_weights without `transformer_lora_adapter_metadata`: the adapter reloads with "
                "lora_alpha = rank (pass the peft config, e.g. diffusers' `_collate_lora_metadata`)"
            )
        if meta_tokens is not None:
            unknown = sorted(set(meta_tokens) - set(META_TOKEN_KEYS))
            if unknown:
                raise ValueError(f"meta_tokens: unknown keys {unknown}; the meta tokens are {list(META_TOKEN_KEYS)}")
        if not is_main_process:
            return
        folder = Path(save_directory)
        if folder.is_file():
            raise ValueError(f"save_lora_weights: {folder} is a file, not a folder")
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / (weight_name or LORA_WEIGHT_NAME_SAFE)

        def write(tmp: Path) -> None:
            cls._save_lora_weights(
                save_directory=folder,
                lora_layers={cls.transformer_name: transformer_lora_layers},
                lora_metadata={cls.transformer_name: transformer_lora_adapter_metadata},
                weight_name=tmp.name,
                save_function=save_function,
                safe_serialization=safe_serialization,
            )

        write_atomic(path, write)
        meta_path = folder / META_TOKENS_WEIGHT_NAME
        if meta_tokens:
            tensors = {key: value.detach().to("cpu").contiguous() for key, value in meta_tokens.items()}
            write_atomic(meta_path, lambda tmp: safetensors.torch.save_file(tensors, str(tmp), {"format": "pt"}))
        elif meta_path.exists():
            logger.warning(f"save_lora_weights: removing the earlier {meta_path} (no meta_tokens given)")
            meta_path.unlink()

    def _adapter_to_save(self, adapter_name: str | None) -> tuple[dict[str, torch.Tensor], dict]:
        """The LoRA layers and peft config of one of the transformer's adapters."""
        from peft.utils import get_peft_model_state_dict

        transformer = getattr(self, self.transformer_name)
        adapters = list(getattr(transformer, "peft_config", {}))
        if not adapters:
            raise ValueError("save_lora_weights: the transformer has no LoRA adapter")
        if adapter_name is None:
            active = [name for name in self.get_active_adapters() if name in adapters]
            adapter_name = (active or adapters)[0]
        if adapter_name not in adapters:
            raise ValueError(f"save_lora_weights: no adapter {adapter_name!r}; the transformer has {adapters}")
        layers = get_peft_model_state_dict(transformer, adapter_name=adapter_name)
        return layers, transformer.peft_config[adapter_name].to_dict()

    def fuse_lora(
        self,
        components: list[str] | None = None,
        lora_scale: float = 1.0,
        safe_fusing: bool = False,
        adapter_names: list[str] | None = None,
        **kwargs,
    ) -> None:
        """Merge the active adapters (or `adapter_names`), times `lora_scale`, into the transformer's weights; the
        loaded meta tokens then stay when the adapters are unloaded."""
        super().fuse_lora(
            components=components or [self.transformer_name],
            lora_scale=lora_scale,
            safe_fusing=safe_fusing,
            adapter_names=adapter_names,
            **kwargs,
        )
        self._meta_tokens_state()["fused"] = True

    def unfuse_lora(self, components: list[str] | None = None, **kwargs) -> None:
        """Take the fused adapters back out of the transformer's weights (the adapters stay loaded)."""
        super().unfuse_lora(components=components or [self.transformer_name], **kwargs)
        self._meta_tokens_state()["fused"] = False

    def unload_lora_weights(self) -> None:
        """Remove every adapter; restore the meta tokens as they were before any adapter set them (unless fused)."""
        super().unload_lora_weights()
        self._restore_meta_tokens()

    def delete_adapters(self, adapter_names: list[str] | str) -> None:
        """Remove these adapters; if one of them set the meta tokens, restore the originals (unless fused)."""
        super().delete_adapters(adapter_names)
        names = [adapter_names] if isinstance(adapter_names, str) else adapter_names
        if self._meta_tokens_state()["owner"] in names:
            self._restore_meta_tokens()

    def _meta_tokens_state(self) -> dict:
        """Per pipeline: the meta tokens before any adapter set them, the adapter whose tokens are in place, and
        whether they were fused."""
        if "_cinedub_meta_tokens" not in self.__dict__:
            self._cinedub_meta_tokens = {"original": None, "owner": None, "fused": False}
        return self._cinedub_meta_tokens

    def _set_meta_tokens(self, meta_tokens: dict[str, torch.Tensor], adapter_name: str) -> None:
        state = self._meta_tokens_state()
        parameters = dict(getattr(self, self.transformer_name).named_parameters())
        if state["original"] is None:
            state["original"] = {key: parameters[key].detach().clone() for key in META_TOKEN_KEYS if key in parameters}
        elif state["owner"] is not None:
            logger.warning(
                f"load_lora_weights: the meta tokens of {adapter_name!r} replace those of {state['owner']!r}"
            )
        self._copy_meta_tokens(meta_tokens)
        state["owner"] = adapter_name

    def _restore_meta_tokens(self) -> None:
        state = self._meta_tokens_state()
        if state["original"] is not None and not state["fused"]:
            self._copy_meta_tokens(state["original"])
        state.update(original=None, owner=None, fused=False)

    def _copy_meta_tokens(self, tensors: dict[str, torch.Tensor]) -> None:
        parameters = dict(getattr(self, self.transformer_name).named_parameters())
        with torch.no_grad():
            for key, value in tensors.items():
                parameters[key].copy_(value.to(parameters[key].device, parameters[key].dtype))


def _local_weight_name(folder: Path, subfolder: str | None, weight_name: str | None) -> str | None:
    """The adapter file of a local folder: `weight_name`, diffusers' default name, or its one other .safetensors."""
    folder = folder / subfolder if subfolder else folder
    if weight_name is not None or not folder.is_dir():
        return weight_name
    if (folder / LORA_WEIGHT_NAME_SAFE).is_file():
        return LORA_WEIGHT_NAME_SAFE
    candidates = sorted(p.name for p in folder.glob("*.safetensors") if p.name != META_TOKENS_WEIGHT_NAME)
    if len(candidates) > 1:
        raise ValueError(f"LoRA {folder}: several .safetensors files ({', '.join(candidates)}): pass weight_name")
    if not candidates and not list(folder.glob("*.bin")):
        raise FileNotFoundError(f"LoRA {folder}: no {LORA_WEIGHT_NAME_SAFE} (or other .safetensors) in the folder")
    return candidates[0] if candidates else None


def _load_meta_tokens(pretrained: str, hub: dict) -> dict[str, torch.Tensor] | None:
    """The meta tokens saved beside an adapter (a local file's folder, a folder, or a hub repo), or None."""
    if is_hub_repo_id(pretrained):
        from huggingface_hub import hf_hub_download
        from huggingface_hub.errors import EntryNotFoundError

        try:
            path = hf_hub_download(
                pretrained,
                META_TOKENS_WEIGHT_NAME,
                subfolder=hub.get("subfolder"),
                revision=hub.get("revision"),
                cache_dir=hub.get("cache_dir"),
                token=hub.get("token"),
                local_files_only=bool(hub.get("local_files_only")),
            )
        except EntryNotFoundError:
            return None
        return safetensors.torch.load_file(path)
    folder = Path(pretrained)
    folder = folder.parent if folder.is_file() else folder / hub["subfolder"] if hub.get("subfolder") else folder
    path = folder / META_TOKENS_WEIGHT_NAME
    return safetensors.torch.load_file(str(path)) if path.is_file() else None


def _check_meta_tokens(transformer: torch.nn.Module, tensors: dict[str, torch.Tensor], source: str) -> None:
    parameters = dict(transformer.named_parameters())
    for key, value in tensors.items():
        if key not in META_TOKEN_KEYS or key not in parameters:
            raise ValueError(
                f"LoRA {source}: {META_TOKENS_WEIGHT_NAME} holds {key!r}, not one of the transformer's "
                f"meta tokens {[k for k in META_TOKEN_KEYS if k in parameters]}"
            )
        if tuple(value.shape) != tuple(parameters[key].shape):
            raise ValueError(
                f"LoRA {source}: {META_TOKENS_WEIGHT_NAME}: {key} has shape {tuple(value.shape)}, the "
                f"transformer's is {tuple(parameters[key].shape)}"
            )


# ----------------------------------------------------------------------------------------------------------------------
# The command line's LoRA helpers (`cinedub dub --lora PATH[:WEIGHT]`, `cinedub lora fuse BASE LORA... OUT`)
# ----------------------------------------------------------------------------------------------------------------------


def parse_lora_spec(text: str, flag: str = "--lora") -> tuple[str, float]:
    """`PATH[:WEIGHT]` -> (PATH, WEIGHT) (default weight 1); the path must be a local file or folder, or a hub id."""
    import math

    path, weight = text, 1.0
    head, sep, tail = text.rpartition(":")
    if sep and head:
        try:
            path, weight = head, float(tail)
        except ValueError:
            pass  # a ':' inside the path itself
    if not math.isfinite(weight):
        raise ValueError(f"{flag} {text}: the weight must be a finite number")
    if not Path(path).exists() and not is_hub_repo_id(path):
        raise FileNotFoundError(f"{flag}: no such LoRA file or folder: {path} (nor a hub repo id like org/name)")
    if Path(path).is_dir():
        _local_weight_name(Path(path), None, None)  # a folder without an adapter file fails here, before any loading
    return path, weight


def apply_loras(pipe: CineDubLoraLoaderMixin, loras: list[tuple[str, float]]) -> list[str]:
    """Load each (path, weight) as adapter `lora_<i>` and activate them all with their weights; returns the names.

    A weight-0 adapter is loaded inert: its LoRA adds nothing and its meta tokens (if any) are not loaded."""
    names = []
    for i, (path, weight) in enumerate(loras):
        names.append(f"lora_{i}")
        pipe.load_lora_weights(path, adapter_name=names[-1], load_meta_tokens=weight != 0)
    if names:
        pipe.set_adapters(names, [weight for _, weight in loras])
    return names


def save_fused_pipeline(
    pipe, loras: list[tuple[str, float]], output: Path, base: str, dtype: torch.dtype | None = None
) -> Path:
    """Fuse `loras` into `pipe`'s transformer, unload the adapters, cast the transformer to `dtype` (fusing is best
    done in float32), and save the plain pipeline (with a model card) to `output`, renamed into place whole. Refuses
    to save if any adapter layer is left."""
    from peft.tuners.tuners_utils import BaseTunerLayer

    from ._files import staged_folder
    from .model_card import fused_model_card

    names = apply_loras(pipe, loras)
    pipe.fuse_lora(adapter_names=names)
    pipe.unload_lora_weights()
    transformer = getattr(pipe, TRANSFORMER_NAME)
    if any(isinstance(m, BaseTunerLayer) for m in transformer.modules()) or getattr(transformer, "peft_config", None):
        raise RuntimeError("lora fuse: adapter layers are still attached after unloading; nothing was saved")
    if dtype is not None:
        transformer.to(dtype)

    def card_of(path: str) -> str | None:
        readme = Path(path) / "README.md"
        return readme.read_text() if readme.is_file() else None

    card = fused_model_card(
        base_model=base if is_hub_repo_id(base) else None,
        base_card=card_of(base),
        lora_cards=[card_of(path) for path, _ in loras],
        loras=loras,
        components=sorted(name for name, component in pipe.components.items() if component is not None),
    )
    with staged_folder(Path(output)) as tmp:
        pipe.save_pretrained(tmp)
        (tmp / "README.md").write_text(card)
    return Path(output)
