"""What a trial is, as plain data: :class:`TrialSpec`, its fingerprint, and the names of its arm.

A spec is picklable and JSON-able (``to_dict``/``from_dict``), so executors send it
to another process or machine; its :meth:`~TrialSpec.settings` are exactly what the
fingerprint covers, the fingerprint every file of the trial records and a rerun
compares (``tests/test_fingerprints.py`` pins them).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from drivefx_core.config import TRAIN_SEED_STRIDE, Config, fingerprint_settings
from drivefx_core.model.norm import LEGACY_NORM
from drivefx_core.provenance import fingerprint


def train_env_seed(seed: int) -> int:
    """Seed of training env 0 of trial ``seed`` (env ``i`` gets this + ``i``)."""
    return TRAIN_SEED_STRIDE * int(seed)


def arm_label(extractor: str, pretrained: bool = False) -> str:
    """``resnet18`` or ``resnet18 (pretrained)``: one row of a summary."""
    return f"{extractor} (pretrained)" if pretrained else extractor


def arm_folder(extractor: str, pretrained: bool = False) -> str:
    """Folder name of an arm (``timm/resnet10t`` -> ``timm__resnet10t``)."""
    slug = extractor.replace("/", "__")
    return f"{slug}-pretrained" if pretrained else slug


@dataclass(frozen=True)
class TrialSpec:
    """Everything a trial needs, as plain (picklable, JSON-able) data.

    :param extractor: registered extractor name.
    :param extractor_kwargs: ``policy_kwargs(extractor, **these)`` (net_arch apart).
    :param seed: trial seed in [0, 999]: PPO/torch seed; training envs ``1000 * seed + i``.
    :param out: the trial folder.
    :param config: the *resolved* :class:`~drivefx_core.config.Config` as a dict.
    :param label: summary row name (``resnet18 (pretrained)``).
    :param notices: what resolution changed (e.g. a reduced n_steps), saved in config.json.
    :param command: the command line that asked for it.
    :param progress: draw a rich progress bar (only on a terminal).
    :param description: progress bar text.
    :param speed_decision: how the arm's ``"auto"`` speed options became the concrete
        values in ``extractor_kwargs`` (:func:`drivefx_core.speed.resolve_auto_options`),
        or None when none was ``"auto"``. Recorded in config.json; the fingerprint
        covers the concrete values.
    """

    extractor: str
    extractor_kwargs: Mapping[str, Any]
    seed: int
    out: str
    config: Mapping[str, Any]
    label: str = ""
    notices: tuple[str, ...] = ()
    command: tuple[str, ...] = ()
    progress: bool = False
    description: str = ""
    speed_decision: Mapping[str, Any] | None = None

    @property
    def pretrained(self) -> bool:
        return bool(self.extractor_kwargs.get("pretrained") or self.extractor_kwargs.get("weights"))

    def settings(self) -> dict[str, Any]:
        """What the fingerprint covers: extractor, its kwargs, seed, result-relevant config.

        ``norm="freeze"`` is left out of the kwargs: trials before drivefx wrote ``norm``
        into BatchNorm arms' settings ran ``freeze`` (the default then) and recorded
        nothing, so a ``freeze`` trial keeps the fingerprint it always had.
        """
        kwargs = dict(self.extractor_kwargs)
        if kwargs.get("norm") == LEGACY_NORM:
            del kwargs["norm"]
        return {
            "extractor": self.extractor,
            "extractor_kwargs": kwargs,
            "seed": int(self.seed),
            "config": fingerprint_settings(Config.from_dict(self.config)),
        }

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.settings())

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["extractor_kwargs"] = dict(self.extractor_kwargs)
        d["config"] = dict(self.config)
        d["notices"] = list(self.notices)
        d["command"] = list(self.command)
        d["speed_decision"] = dict(self.speed_decision) if self.speed_decision else None
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrialSpec:
        d = dict(d)
        d["notices"] = tuple(d.get("notices", ()))
        d["command"] = tuple(d.get("command", ()))
        return cls(**d)


def make_trial_spec(
    extractor: str,
    seed: int,
    out: str | os.PathLike,
    config: Config,
    *,
    pretrained: bool | None = None,
    notices: Sequence[str] = (),
    command: Sequence[str] = (),
    progress: bool = False,
    description: str = "",
    extractor_kwargs: Mapping[str, Any] | None = None,
    speed_decision: Mapping[str, Any] | None = None,
) -> TrialSpec:
    """A :class:`TrialSpec` for ``extractor``/``seed`` from a resolved config.

    ``extractor_kwargs`` (default: the config's for this extractor) are the arm's
    with its ``"auto"`` speed options already made concrete at planning, and
    ``speed_decision`` says how (see :class:`TrialSpec`).
    """
    if extractor_kwargs is None:
        extractor_kwargs = config.extractor_kwargs(extractor, pretrained=pretrained)
    kwargs = dict(extractor_kwargs)
    pre = bool(kwargs.get("pretrained") or kwargs.get("weights"))
    return TrialSpec(
        extractor=extractor,
        extractor_kwargs=kwargs,
        seed=int(seed),
        out=str(out),
        config=config.to_dict(),
        label=arm_label(extractor, pre),
        notices=tuple(notices),
        command=tuple(str(c) for c in command),
        progress=progress,
        description=description,
        speed_decision=dict(speed_decision) if speed_decision else None,
    )
