"""The constraint sandbox: untrusted constraint programs run in a separate worker process.

Host side (imported as this package): `host.Sandbox` and its value types (`records.py`), the worker
process and its wire (`process.py`), the per-version compile step (`compiled.py`), the batched
rewrite of a program's functions (`transform.py`), an evaluation's time (`timeouts.py`) and
`Sandbox.evaluator`'s callable (`evaluator.py`). Worker side (loaded flat from this folder by a
`python -I` interpreter that imports nothing of `pipeline`): `worker.py` (the request loop and the
resource limits), `layers.py` (its OS layers: privilege drop, namespaces, seccomp; see
docs/sandbox.md), `programs.py` (load and evaluate), `runtime.py` (the restricted namespaces) with
`batched.py`, `batched_numpy.py`, `safe_builtins.py` and `predication.py`. Read by both sides:
`whitelist.py` (the validator `pipeline.constraints.validate` and the worker's namespaces) and
`caps.py` (the caps on messages).

The host-side names are exported by `pipeline.constraints` (`Sandbox`, `SandboxConfig`, `EvalResult`,
...); this package's `__init__` imports nothing, because the worker's modules and `whitelist.py` must
load without the host side (the validator reads `whitelist` while `host` imports the validator).
"""
