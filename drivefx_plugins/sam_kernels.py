"""sam_msnet's C++ CPU kernels (``csrc/sam_block.cpp``), compiled on first use.

The attention block of :mod:`drivefx_plugins.sam_msnet` is memory-bound on CPU:
a dozen torch kernels each stream the full-size map. The four kernels in
``csrc/sam_block.cpp`` do the block's full-size work in four passes (two
forward, two backward) over NCHW maps, in float32, float64, bfloat16 and
float16. They are built with :func:`torch.utils.cpp_extension.load` (a C++
compiler, and ninja, which pip installs with drivefx; about 11 s once on the
2-core reference machine, then cached under ``$TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``) the first time a block runs on a CPU tensor.
Later processes load the finished build directly (see :func:`_build`).

``DRIVEFX_SAM_KERNEL`` chooses:

* ``auto`` (default): the C++ kernels if they build, else the torch ops, with
  one warning that says why;
* ``cpp``: the C++ kernels, or an error if they cannot be built;
* ``torch``: never build them; torch ops only.

Both paths compute the same function (tests compare them); the C++ one sums in
a different order, so results agree to float rounding, not bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import sysconfig
import threading
import warnings
from pathlib import Path
from typing import Any

import torch

from drivefx_core import ConfigError

SOURCE = Path(__file__).with_name("csrc") / "sam_block.cpp"
ENV_VAR = "DRIVEFX_SAM_KERNEL"
MODES = ("auto", "cpp", "torch")
#: build name; the extension cache rebuilds when the source or the flags change
BUILD_NAME = "drivefx_sam_block"
#: x86 vector flags per torch CPU capability, as torch builds its own CPU kernels; the
#: capability is part of the build name, so a cache shared by different CPUs stays valid
_VECTOR_FLAGS = {
    "AVX512": ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mavx512dq", "-mavx2", "-mfma", "-mf16c"],
    "AVX2": ["-mavx2", "-mfma", "-mf16c"],
}

_lock = threading.Lock()
_built: dict[str, Any] = {}  # {"ops": torch.ops namespace or None, "error": str or None}


def mode() -> str:
    """The ``DRIVEFX_SAM_KERNEL`` setting, checked."""
    value = os.environ.get(ENV_VAR, "auto").strip().lower() or "auto"
    if value not in MODES:
        raise ConfigError(
            f"{ENV_VAR}={value!r} is not one of {', '.join(MODES)}; unset it to use the C++ "
            "kernels when they build."
        )
    return value


def _capability() -> str:
    """torch's CPU capability here (``AVX512``, ``AVX2``, ``DEFAULT``...); x86 flags only on x86."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return "DEFAULT"
    return torch.backends.cpu.get_cpu_capability()


_STAMP = "drivefx-build.json"


def _build_spec() -> tuple[str, Path, list[str], str]:
    """``(name, build directory, cflags, key)`` of this machine's build.

    The directory sits under torch's extension root (``$TORCH_EXTENSIONS_DIR``
    or its default) and names the CPU capability, Python and torch, so one cache
    shared by several machines or environments stays valid; ``key`` hashes the
    source and the flags.
    """
    cpp_extension = _cpp_extension()
    capability = _capability()
    name = f"{BUILD_NAME}_{capability.lower()}"
    # OpenMP: at::parallel_for runs its threads through the pragma in ATen's header;
    # libgomp.so.1 resolves to the one torch has already loaded
    cflags = ["-O3", "-fopenmp", *_VECTOR_FLAGS.get(capability, [])]
    root = os.environ.get("TORCH_EXTENSIONS_DIR") or cpp_extension.get_default_build_root()
    folder = f"{name}-py{sys.version_info[0]}{sys.version_info[1]}-torch{torch.__version__}"
    digest = hashlib.sha256(SOURCE.read_bytes() + " ".join(cflags).encode()).hexdigest()[:16]
    return name, Path(root) / folder, cflags, digest


def _pip_ninja_on_path() -> None:
    """Let torch's build find the ``ninja`` that pip installed with drivefx.

    torch runs ``ninja`` from ``PATH``; an environment used without activating it
    (its python or ``drivefx`` script called by path) has pip's ninja only in its
    scripts folder. That folder goes to the end of ``PATH``: a system ninja still wins.
    """
    if shutil.which("ninja"):
        return
    scripts = sysconfig.get_path("scripts")
    if scripts and shutil.which("ninja", path=scripts):
        os.environ["PATH"] = os.pathsep.join(filter(None, [os.environ.get("PATH", ""), scripts]))


def _cpp_extension() -> Any:
    # importing cpp_extension logs a CUDA_HOME warning on CPU-only machines: not ours to show
    ext_log = logging.getLogger("torch.utils.cpp_extension")
    level = ext_log.level
    ext_log.setLevel(logging.ERROR)
    try:
        from torch.utils import cpp_extension
    finally:
        ext_log.setLevel(level)
    return cpp_extension


def _build() -> None:
    """Load the kernels: straight from a finished build, else build them.

    ``cpp_extension.load`` runs its build step (ninja, under a lock in the
    build directory) in every process, even when nothing needs building; torch
    before 2.14 waits forever on a lock file that a killed process left behind.
    A finished build is loaded directly instead: its stamp names the source
    and flags it was built from.
    """
    name, build_dir, cflags, key = _build_spec()
    library = build_dir / f"{name}.so"
    stamp = build_dir / _STAMP
    try:
        built = json.loads(stamp.read_text(encoding="utf-8")).get("key") == key and library.exists()
    except (OSError, ValueError):
        built = False
    if built:
        torch.ops.load_library(str(library))
        return
    build_dir.mkdir(parents=True, exist_ok=True)
    _pip_ninja_on_path()
    _cpp_extension().load(
        name=name,
        sources=[str(SOURCE)],
        extra_cflags=cflags,
        extra_ldflags=["-fopenmp"],
        build_directory=str(build_dir),
        is_python_module=False,
        verbose=False,
    )
    tmp = stamp.with_name(f"{_STAMP}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"key": key, "source": str(SOURCE), "cflags": cflags}), encoding="utf-8")
    os.replace(tmp, stamp)


def cpu_ops() -> Any | None:
    """``torch.ops.drivefx_sam`` (built on first call), or ``None`` for the torch ops.

    ``None`` when ``DRIVEFX_SAM_KERNEL=torch``, or with ``auto`` when the build
    failed (warned once). Raises with ``cpp`` when the build fails.
    """
    chosen = mode()
    if chosen == "torch":
        return None
    if not _built:  # called by every block's forward: the lock only until the first build is done
        _build_once(chosen)
    if _built["ops"] is None and chosen == "cpp":
        raise RuntimeError(
            f"sam_msnet: {ENV_VAR}=cpp but its C++ CPU kernels did not build ({_built['error']}); "
            f"install g++ and ninja, or set {ENV_VAR}=auto to fall back to the torch ops."
        )
    return _built["ops"]


def _build_once(chosen: str) -> None:
    with _lock:
        if not _built:
            try:
                _build()
                _built.update(ops=torch.ops.drivefx_sam, error=None)
            except Exception as exc:  # compiler, ninja, headers: any of them can be missing
                lines = str(exc).strip().splitlines()
                reason = f"{type(exc).__name__}: {lines[-1] if lines else ''}"
                _built.update(ops=None, error=reason)
                if chosen == "auto":
                    warnings.warn(
                        f"sam_msnet: its C++ CPU kernels did not build ({reason}); using the "
                        f"slower torch ops. Install g++ and ninja, or set {ENV_VAR}=torch to "
                        "skip the build.",
                        RuntimeWarning,
                        stacklevel=3,
                    )


def status() -> dict[str, Any]:
    """What the blocks use in this process: ``{"mode", "kernel": "cpp"|"torch"|None, "error"}``.

    ``kernel`` is ``None`` until the first block ran on CPU (nothing built yet).
    """
    chosen = mode()
    if chosen == "torch":
        return {"mode": chosen, "kernel": "torch", "error": None}
    if not _built:
        return {"mode": chosen, "kernel": None, "error": None}
    return {"mode": chosen, "kernel": "cpp" if _built["ops"] is not None else "torch",
            "error": _built["error"]}
