"""The constraint sandbox: untrusted constraint programs run in a separate worker process.

Host side (imported as this package): `host.Sandbox` and its value types (`records.py`), the worker
process and its wire (`process.py`), the per-version compile step (`compiled.py`) and the batched
rewrite of a program's functions (`transform.py`). Worker side (loaded flat from this folder by a
`python -I` interpreter that imports nothing of `pipeline`): `worker.py` (the request loop and the
resource limits), `programs.py` (load and evaluate), `runtime.py` (the restricted namespaces) with
`batched.py`, `batched_numpy.py`, `safe_builtins.py` and `predication.py`. `whitelist.py` is read by
both sides: the validator (`pipeline.constraints.validate`) and the worker's namespaces.

`Sandbox` and `BatchEvaluator` are loaded from `host` on first use: the validator imports
`whitelist` from this package and `host` imports the validator, so importing `host` here would make
a circle.
"""

from __future__ import annotations

from pipeline.constraints.sandbox.records import EvalResult, Rescore, ResidentInputs, SandboxConfig

__all__ = ["BatchEvaluator", "EvalResult", "Rescore", "ResidentInputs", "Sandbox", "SandboxConfig"]
_FROM_HOST = ("BatchEvaluator", "Sandbox")


def __getattr__(name: str):
    """`Sandbox` and `BatchEvaluator`, from `host` on first use (PEP 562)."""
    if name in _FROM_HOST:
        from pipeline.constraints.sandbox import host  # lazy: host -> validator -> this package (a circle if eager)

        return getattr(host, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
