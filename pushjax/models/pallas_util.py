"""What the fused Pallas (Triton) kernels share: the launch and an angle wrap that lowers to Triton."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def default_interpret(interpret: bool | None) -> bool:
    """``interpret`` as given, else True off GPUs (Pallas' interpreter: slow, for tests)."""
    return jax.default_backend() != "gpu" if interpret is None else interpret


def launch(kernel, grid, in_specs, out_specs, out_shape, num_warps: int, interpret: bool | None):
    """``pl.pallas_call`` with Triton's launch setup (``num_warps``, one pipeline stage) on a GPU,
    or in the interpreter (``interpret``, default: off GPUs)."""
    from jax.experimental import pallas as pl  # on use: Pallas loads only for a fused kernel

    interpret = default_interpret(interpret)
    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu  # GPU only: Triton's lowering

        kwargs["compiler_params"] = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
    return pl.pallas_call(
        kernel, out_shape=out_shape, grid=grid, in_specs=in_specs, out_specs=out_specs, interpret=interpret, **kwargs
    )


def wrap_angle(theta):
    """:func:`pushjax.se2.wrap_angle` (to [-pi, pi)) written with ``floor``, which Triton lowers."""
    return theta - 2.0 * jnp.pi * jnp.floor((theta + jnp.pi) / (2.0 * jnp.pi))
