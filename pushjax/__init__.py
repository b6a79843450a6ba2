"""pushjax: GPU-batched model predictive control in JAX for pushing a block with a nonholonomic car."""

import os as _os

__version__ = "0.1.0"

# XLA's concurrency-optimised CPU scheduler (on by default) deadlocked batched MJX programs of 256 or
# more worlds on a 2-core CPU (jax 0.10.2; `pushjax generate --set data.shard_size=256`: every thread
# waits on a futex at 0 % CPU, while 128 worlds run). With it off they run at the same speed. Set only
# where the user's XLA_FLAGS do not name the flag; it acts if no JAX backend has started yet.
CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if CPU_SCHEDULER_FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {CPU_SCHEDULER_FLAG}=false".strip()
