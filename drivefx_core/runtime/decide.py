"""The speed decisions: what ``"auto"`` becomes for an extractor on this machine.

Speed options of the extractor: bf16 autocast, channels_last, torch.compile, threads.

Every option is off by default (fp32, contiguous NCHW, eager: SB3's defaults,
the baseline). ``"auto"`` never assumes: it times a PPO-sized training step
(forward + backward + Adam at batch 64) for each candidate setting on this
machine, picks the fastest, and caches the decision (see :func:`resolve_speed`).
On the 2-core AVX512-BF16/AMX CPU the field notes measured MobileNetV3-Small
*slower* in bf16, so a per-backbone measurement is the only safe rule.

What the options change:

* ``precision="bf16"``: the extractor's forward runs under
  ``torch.autocast(device, torch.bfloat16)`` (convolutions and matmuls in bf16,
  reductions in fp32) and its output is cast back to float32, so SB3's policy
  and value heads stay in fp32. Numerics change (about 3 significant digits in
  the convolutions): :func:`resolve_speed` reports it so a trial can record it.
* ``channels_last=True``: the backbone's 4-D weights and the input are stored
  NHWC (``torch.channels_last``). Same maths; results equal up to float
  rounding order.
* ``compile=True``: the extractor's forward goes through ``torch.compile``
  (inductor; needs a C++ compiler on CPU). The first calls per input shape
  compile (tens of seconds); worthwhile for long runs only.
* :func:`set_threads`: torch intra-op / inter-op thread counts (process-wide).

The harness records :func:`resolve_speed`'s dict and passes
:func:`speed_kwargs` of it to ``policy_kwargs`` (concrete values, no "auto"),
so a trial's fingerprint names what really ran.
"""

from __future__ import annotations

import hashlib
import json
import statistics
import time
from collections.abc import Mapping, Sequence
from typing import Any

from drivefx_core.model.extractor import build_concrete
from drivefx_core.optim import SB3_ADAM_EPS
from drivefx_core.options import (
    AUTO_OPTIONS,
    NOT_BUILD_OPTIONS,
    PAPER_OBS_SHAPE,
    SPEED_DEFAULTS,
    check_fused_adam,
    check_speed_options,
)
from drivefx_core.registry import get_registry
from drivefx_core.runtime.cache import (
    _jsonable,
    cache_path,
    read_cache,
    write_cache_entry,
)
from drivefx_core.runtime.machine import (
    bf16_supported,
    machine_info,
    resolve_device,
    threads,
)
from drivefx_core.runtime.timing import (
    interleaved,
    train_step_fn,
)

#: Batch of the calibration step: PPO's default minibatch.
CALIBRATION_BATCH = 64
CALIBRATION_REPEATS = 3
#: A candidate that is not the baseline (fp32, NCHW) must be this much faster to be chosen.
CALIBRATION_MARGIN = 0.05


# -- options ----------------------------------------------------------------------


def candidates(precision: Any, channels_last: Any, device: Any) -> list[tuple[str, bool]]:
    """The concrete (precision, channels_last) pairs "auto" chooses from."""
    precs = ["fp32", "bf16"] if precision == "auto" else [precision]
    if precision == "auto" and not bf16_supported(device):
        precs = ["fp32"]
    cls = [False, True] if channels_last == "auto" else [bool(channels_last)]
    return [(p, c) for p in precs for c in cls]


def label(precision: str, channels_last: bool, compile: bool = False) -> str:
    """``fp32``, ``bf16+channels_last``, ``fp32+compile`` ..."""
    parts = [precision] + (["channels_last"] if channels_last else []) + (["compile"] if compile else [])
    return "+".join(parts)


def speed_kwargs(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The concrete ``precision``/``channels_last``/``compile`` of a :func:`resolve_speed` result.

    Pass them to ``policy_kwargs`` (or ``DrivefxExtractor``) so what runs, and
    what the trial's fingerprint records, is never "auto".
    """
    return {k: settings[k] for k in SPEED_DEFAULTS}


def policy_speed_kwargs(settings: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`speed_kwargs` plus the optimizer's ``fused_adam``: all of it for ``policy_kwargs``."""
    return {**speed_kwargs(settings), "fused_adam": bool(settings.get("fused_adam", False))}


def cache_key(
    extractor: str,
    obs_shape: Sequence[int],
    device: Any,
    cands: Sequence[tuple[str, bool]],
    *,
    compile: bool = False,
    extractor_kwargs: Mapping[str, Any] | None = None,
    batch_size: int = CALIBRATION_BATCH,
    origin: str = "",
) -> tuple[str, dict[str, Any]]:
    """``(digest, fields)``: one decision per extractor, shape, device, torch, CPU and threads.

    ``origin`` (``"distribution==version"`` of the plugin that provides the
    extractor) is part of the key: a new release of a backbone's code can change
    which settings are fastest, so it is measured again.
    """
    m = machine_info(device)
    fields = {
        "extractor": extractor,
        "origin": origin,
        "obs_shape": [int(s) for s in obs_shape],
        "device": m["device"],
        "device_name": m["device_name"],
        "torch": m["torch"],
        "cpu_capability": m["cpu_capability"],
        "cpu_bf16_flags": m["cpu_bf16_flags"],
        "threads": m["threads"],
        "candidates": [label(p, c) for p, c in cands],
        "compile": bool(compile),
        "batch_size": int(batch_size),
        "extractor_kwargs": _jsonable(dict(extractor_kwargs or {})),
    }
    digest = hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:20]
    return digest, fields



# -- calibration and resolution ------------------------------------------------------------


def _build(extractor: str, obs_shape: Sequence[int], extractor_kwargs: Mapping[str, Any], **speed: Any):
    return build_concrete(extractor, obs_shape, **dict(extractor_kwargs), **speed)


def calibrate(
    extractor: str,
    obs_shape: Sequence[int],
    cands: Sequence[tuple[str, bool]],
    device: Any = "auto",
    *,
    compile: bool = False,
    extractor_kwargs: Mapping[str, Any] | None = None,
    batch_size: int = CALIBRATION_BATCH,
    repeats: int = CALIBRATION_REPEATS,
) -> dict[str, Any]:
    """Time a training step per candidate (interleaved); return the decision.

    Candidates are compared on their fastest repetition (``best_obs_per_s``;
    medians are recorded as ``obs_per_s``). The baseline (fp32, NCHW, when it is a candidate) is kept unless another
    candidate is more than :data:`CALIBRATION_MARGIN` faster: a change of
    numerics or layout must buy a real speed-up.
    """
    import torch

    dev = resolve_device(device)
    fns = {}
    with torch.inference_mode(False), torch.enable_grad():
        for p, c in cands:
            module = _build(extractor, obs_shape, extractor_kwargs or {}, precision=p, channels_last=c, compile=compile)
            fns[label(p, c)] = train_step_fn(module, dev, batch_size, obs_shape)
        times = interleaved(fns, max(1, int(repeats)), dev, warmup=1)
    # The decision uses each candidate's fastest repetition: on a shared machine a
    # neighbour only ever adds time, so the minimum is the least disturbed estimate.
    fastest = {k: min(v) for k, v in times.items()}
    obs_per_s = {k: batch_size / statistics.median(v) for k, v in times.items()}
    best = min(fastest, key=fastest.get)
    base = label("fp32", False)
    if base in fastest and best != base and fastest[best] > fastest[base] * (1 - CALIBRATION_MARGIN):
        best = base
    p, c = next((p, c) for p, c in cands if label(p, c) == best)
    return {
        "precision": p,
        "channels_last": c,
        "obs_per_s": {k: round(v, 2) for k, v in obs_per_s.items()},  # medians
        "best_obs_per_s": {k: round(batch_size / v, 2) for k, v in fastest.items()},
        "seconds": {k: [round(t, 5) for t in v] for k, v in times.items()},
        "batch_size": int(batch_size),
        "repeats": int(repeats),
        "margin": CALIBRATION_MARGIN,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def resolve_speed(
    extractor: str,
    obs_shape: Sequence[int] = PAPER_OBS_SHAPE,
    precision: str = "fp32",
    channels_last: bool | str = False,
    device: Any = "auto",
    *,
    compile: bool = False,
    extractor_kwargs: Mapping[str, Any] | None = None,
    batch_size: int | None = None,
    repeats: int | None = None,
    use_cache: bool = True,
    recalibrate: bool = False,
    fused_adam: bool | str = False,
) -> dict[str, Any]:
    """The concrete speed settings for ``extractor`` on ``device``, as a JSON-able dict.

    Explicit values are returned as they are. ``"auto"`` (precision and/or
    channels_last) is decided by :func:`calibrate`, cached in
    ``$DRIVEFX_CACHE_DIR/speed.json`` (default ``~/.cache/drivefx/speed.json``)
    per extractor, options, observation shape, device, torch version, CPU
    capability and thread count; a cached decision is reused unless
    ``recalibrate``. ``batch_size`` and ``repeats`` of the calibration default
    to :data:`CALIBRATION_BATCH` (64) and :data:`CALIBRATION_REPEATS` (3). Keys of the result:

    ``precision``, ``channels_last``, ``compile`` (concrete: pass
    :func:`speed_kwargs` of this to ``policy_kwargs``); ``requested`` (what was
    asked); ``label`` (e.g. ``bf16+channels_last``); ``numerics`` (``"fp32"`` or
    ``"bf16 autocast in the extractor, fp32 output"``); ``source``
    (``explicit`` | ``cache`` | ``calibrated`` | ``only-candidate``);
    ``calibration`` (timings, or None); ``cache_file``; and
    :func:`machine_info` (device, torch, cpu_capability, bf16_supported, threads...);
    ``fused_adam`` (the optimizer option, concrete) and ``optimizer`` (how it was
    decided, :func:`resolve_fused_adam`): pass
    :func:`policy_speed_kwargs` of the result to ``policy_kwargs`` for all of them.
    """
    check_speed_options(precision, channels_last, compile)
    batch_size = int(batch_size or CALIBRATION_BATCH)
    repeats = int(repeats or CALIBRATION_REPEATS)
    spec = get_registry().get(extractor)
    name = spec.name
    dev = resolve_device(device)
    requested = {"precision": precision, "channels_last": channels_last, "compile": compile}
    cands = candidates(precision, channels_last, dev)
    source, calibration = "explicit", None
    path = cache_path()
    if len(cands) > 1:
        key, fields = cache_key(name, obs_shape, dev, cands, compile=compile,
                                extractor_kwargs=extractor_kwargs, batch_size=batch_size,
                                origin=f"{spec.distribution}=={spec.version}" if spec.distribution else "")
        entry = read_cache(path).get(key) if use_cache and not recalibrate else None
        if entry and {"precision", "channels_last"} <= set(entry):
            source, calibration = "cache", entry
        else:
            calibration = calibrate(name, obs_shape, cands, dev, compile=compile,
                                    extractor_kwargs=extractor_kwargs, batch_size=batch_size,
                                    repeats=repeats)
            calibration["key"] = fields
            source = "calibrated"
            if use_cache:
                write_cache_entry(path, key, calibration)
        prec, cl = calibration["precision"], bool(calibration["channels_last"])
    else:
        prec, cl = cands[0]
        if "auto" in (precision, channels_last):
            source = "only-candidate"
    fused, optimizer = resolve_fused_adam(
        fused_adam, name, obs_shape, dev, extractor_kwargs, use_cache=use_cache and not recalibrate
    )
    return {
        "extractor": name,
        "obs_shape": [int(s) for s in obs_shape],
        "precision": prec,
        "channels_last": cl,
        "compile": bool(compile),
        "fused_adam": fused,
        "optimizer": optimizer,
        "label": label(prec, cl, compile) + ("+fused_adam" if fused else ""),
        "numerics": "bf16 autocast in the extractor, fp32 output" if prec == "bf16" else "fp32",
        "requested": requested,
        "source": source,
        "calibration": calibration,
        "cache_file": str(path) if len(cands) > 1 and use_cache else None,
        **machine_info(dev),
    }



# -- the optimizer option: SB3's Adam or torch's fused Adam (drivefx_core.optim) ----------

#: Timed optimizer steps per variant in the fused_adam "auto" measurement (after one warm-up).
FUSED_ADAM_REPEATS = 5


def _adam_step_fns(params: Sequence[Any]) -> dict[str, Any]:
    import torch

    fns = {}
    for fused in (False, True):
        copies = [p.detach().clone().requires_grad_(True) for p in params]
        for c in copies:
            c.grad = torch.randn_like(c)
        opt = torch.optim.Adam(copies, lr=3e-4, eps=SB3_ADAM_EPS, fused=fused or None)
        fns["fused" if fused else "loop"] = opt.step
    return fns


def measure_fused_adam(
    extractor: str,
    obs_shape: Sequence[int] = PAPER_OBS_SHAPE,
    device: Any = "auto",
    extractor_kwargs: Mapping[str, Any] | None = None,
    repeats: int = FUSED_ADAM_REPEATS,
) -> dict[str, Any]:
    """Time Adam's step over ``extractor``'s parameters, SB3's loop against fused.

    Returns ``{"fused_adam": bool, "seconds": {"loop": [...], "fused": [...]},
    "params": n}``; fused wins only when its fastest step is more than
    ``CALIBRATION_MARGIN`` faster than the loop's fastest.
    """
    dev = resolve_device(device)
    module = _build(extractor, obs_shape, dict(extractor_kwargs or {})).to(dev)
    params = [p for p in module.parameters() if p.requires_grad]
    times = interleaved(_adam_step_fns(params), repeats, dev, warmup=1)
    fused = min(times["fused"]) < (1.0 - CALIBRATION_MARGIN) * min(times["loop"])
    return {"fused_adam": bool(fused), "seconds": times, "params": sum(p.numel() for p in params)}


def resolve_fused_adam(
    value: Any,
    extractor: str,
    obs_shape: Sequence[int] = PAPER_OBS_SHAPE,
    device: Any = "auto",
    extractor_kwargs: Mapping[str, Any] | None = None,
    *,
    use_cache: bool = True,
) -> tuple[bool, dict[str, Any]]:
    """``(fused, record)`` for the option ``value``; "auto" is measured once, then cached.

    ``record`` says what ran: ``{"requested", "fused_adam", "source"
    ("explicit" | "cache" | "measured"), "measurement"}``.
    """
    check_fused_adam(value)
    if value != "auto":
        return bool(value), {"requested": value, "fused_adam": bool(value), "source": "explicit",
                             "measurement": None}
    dev = resolve_device(device)
    m = machine_info(dev)
    fields = {"what": "fused_adam", "extractor": extractor,
              "obs_shape": [int(s) for s in obs_shape],
              "extractor_kwargs": _jsonable(dict(extractor_kwargs or {})),
              **{k: m[k] for k in ("device", "device_name", "torch", "cpu_capability", "threads")}}
    key = "optim-" + hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:20]
    path = cache_path()
    entry = read_cache(path).get(key) if use_cache else None
    source = "cache"
    if not entry or "fused_adam" not in entry:
        entry = {**measure_fused_adam(extractor, obs_shape, dev, extractor_kwargs), "key": fields}
        source = "measured"
        if use_cache:
            write_cache_entry(path, key, entry)
    fused = bool(entry["fused_adam"])
    return fused, {"requested": value, "fused_adam": fused, "source": source, "measurement": entry}


# -- "auto" resolved once, at planning -------------------------------------------

#: What a recorded decision depends on besides the model and its options: a
#: decision is reused only on a machine with the same facts.
_DECISION_MACHINE_KEYS: tuple[str, ...] = ("device", "device_name", "torch", "cpu_capability", "threads")


def speed_request(extractor_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The speed options an arm asked for (only the keys it sets)."""
    return {k: extractor_kwargs[k] for k in AUTO_OPTIONS if k in extractor_kwargs}


def resolve_auto_options(
    extractor: str,
    extractor_kwargs: Mapping[str, Any],
    obs_shape: Sequence[int],
    device: Any = "auto",
    *,
    torch_threads: int = 0,
    recorded: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``(concrete_kwargs, decision)``: every ``"auto"`` speed option of an arm made concrete.

    A study calls this once per arm when it plans, so every seed of the arm runs
    with the same values and the trial fingerprints cover them (a resumed trial
    never re-decides on another machine). ``decision`` records what was asked,
    what was chosen, on which machine, and how (``{"request", "concrete",
    "machine", "source"}``); it is ``None`` when nothing was ``"auto"``.
    ``recorded`` is an earlier decision (study.json): it is reused as it is when
    the request and the machine facts match, so a wiped calibration cache cannot
    flip a study half-way; otherwise the options are measured again
    (:func:`resolve_speed`, cached) at the trial's thread count ``torch_threads``
    (0: torch's default).
    """
    request = speed_request(extractor_kwargs)
    if "auto" not in request.values():
        return dict(extractor_kwargs), None
    with threads(torch_threads or None):
        facts = machine_info(device)
    machine = {k: facts[k] for k in _DECISION_MACHINE_KEYS}
    if recorded and recorded.get("request") == request and recorded.get("machine") == machine:
        concrete, source = dict(recorded["concrete"]), "study record"
    else:
        build_kw = {k: v for k, v in extractor_kwargs.items() if k not in NOT_BUILD_OPTIONS}
        with threads(torch_threads or None):
            settings = resolve_speed(
                extractor, obs_shape,
                precision=request.get("precision", "fp32"),
                channels_last=request.get("channels_last", False),
                device=device,
                compile=bool(extractor_kwargs.get("compile", False)),
                extractor_kwargs=build_kw,
                fused_adam=request.get("fused_adam", False),
            )
        concrete = {k: settings[k] for k in request}
        source = settings["source"]
        if request.get("fused_adam") == "auto":
            source = f"{source}; fused_adam: {settings['optimizer']['source']}"
    decision = {"request": request, "concrete": concrete, "machine": machine, "source": source}
    return {**extractor_kwargs, **concrete}, decision

