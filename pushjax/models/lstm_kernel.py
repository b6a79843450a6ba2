"""The LSTM's K open-loop rollouts as one fused GPU kernel (Pallas on Triton).

An XLA program of the rollout launches several kernels per horizon step (encoders, gate product, gates,
heads), so on a GPU it is bound by launches, not arithmetic. Here one kernel does it all. Each program
takes ``block`` candidates and runs the whole horizon in registers: pose and control encoders, gate
products, cell, chained heads and pose update. It reads the weights from L2 at every step.

    fused = prepare(params, config)                        # once per set of weights (host side)
    rels = rollout(fused, c0, h0, rel0, controls)          # (K, T, 3), inside jit

:meth:`LSTMModel.fused_params` puts ``fused`` into the params, and the MPC does that on a GPU
when ``mpc.fused_kernel`` asks, so its rollouts take this path. On other backends the kernel runs in
Pallas' interpreter (slow, for tests).

Every width is zero-padded to a power of two, as Triton's blocks need. Padded hidden units start at
zero and stay there, so the result equals :meth:`LSTMModel.rollout_world`; a test checks that in
interpreter mode. Products run with bfloat16 weights (``precision="bf16"``, the default and the
fastest), in TF32 (``"tf32"``) or in full float32 (``"ieee"``). The per-step weight reads bound the
kernel. On an H100 only bf16 beats XLA's rollout, by 2.1x at K=4096, H=30 with hidden 128; with 200
hidden units (padded to 256) it spills registers and is slower than XLA (BENCHMARKS.md). ``chunk=128``
runs the products over the hidden state in 128-unit pieces, so no weight tile is wider than 128 x 128;
it is tested equal to XLA but not yet timed on a GPU, so the default keeps whole products.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pushjax.models.pallas_util import default_interpret, launch, wrap_angle

POSE_IN = 16  # pose (3) and control (2) inputs are padded to Triton's smallest product width


def _pow2(n: int, least: int = 16) -> int:
    return max(least, 1 << math.ceil(math.log2(max(1, n))))


def _pad(a, rows: int, cols: int):
    a = np.asarray(a, np.float32).reshape(-1, np.shape(a)[-1]) if np.ndim(a) > 1 else np.asarray(a, np.float32)[None]
    out = np.zeros((rows, cols), np.float32)
    out[: a.shape[0], : a.shape[1]] = a
    return out


def _mlp_layers(p: dict, in_width: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Padded (kernel, bias) of each Dense layer of an MLP parameter dict, input padded to ``in_width``."""
    out, width = [], in_width
    for i in range(len(p)):
        k, b = np.asarray(p[f"dense{i}"]["kernel"]), np.asarray(p[f"dense{i}"]["bias"])
        cols = _pow2(k.shape[1])
        out.append((_pad(k, width, cols), _pad(b, 1, cols)))
        width = cols
    return out


class FusedLSTM(struct.PyTreeNode):
    """The LSTM's weights padded and split for :func:`rollout`; the rest is static launch setup."""

    weights: dict[str, Any]
    hidden: int = struct.field(pytree_node=False)
    hp: int = struct.field(pytree_node=False)  # hidden padded to a power of two
    precision: str = struct.field(pytree_node=False)  # tf32 | ieee | bf16
    block: int = struct.field(pytree_node=False, default=32)  # candidates per program
    num_warps: int = struct.field(pytree_node=False, default=8)
    interpret: bool = struct.field(pytree_node=False, default=False)
    hoist_controls: bool = struct.field(pytree_node=False, default=False)
    chunk: int = struct.field(pytree_node=False, default=0)  # hidden units per product (divides hp; 0: hp)


def launch_defaults(hp: int) -> dict:
    """Candidates per program, warps, hoisting and product chunk for a hidden width padded to ``hp``,
    the fastest measured in bf16 at K=4096, H=30 on an H100 (BENCHMARKS.md): 32 x 8 with hoisted
    controls at 128 (0.99 ms against XLA's 2.10); 16 x 8 hoisted at 256, where larger blocks spill
    registers (3.3 ms, slower than XLA's 2.6). Products span the whole padded width: chunks of 128
    units (``chunk=128`` at 256, which loads no weight tile wider than 128 x 128) are tested for
    equality but not yet timed on a GPU."""
    if hp <= 128:
        return {"block": 32, "num_warps": 8, "hoist_controls": True, "chunk": hp}
    return {"block": 16, "num_warps": 8, "hoist_controls": True, "chunk": hp}


def prepare(
    params: dict,
    config,
    precision: str = "bf16",
    block: int | None = None,
    num_warps: int | None = None,
    interpret: bool | None = None,
    hoist_controls: bool | None = None,
    chunk: int | None = None,
) -> FusedLSTM:
    """The LSTM's weights padded and split for :func:`rollout`. ``interpret`` defaults to True off GPUs;
    ``block``, ``num_warps``, ``hoist_controls`` and ``chunk`` left None take :func:`launch_defaults`.

    ``chunk``: hidden units per product (a power of two, 16 up to the padded width): the gate and head
    products over the hidden state run in ``hp / chunk`` pieces, so each weight tile stays small.

    ``hoist_controls``: the control encoder and its gate rows, which do not depend on the recurrent
    state, run before the kernel as a few large XLA products over all K x T controls; the kernel then
    reads their gate pre-activations (stored in the product dtype) instead of 7 of its 21 products per
    step."""
    if precision not in ("tf32", "ieee", "bf16"):
        raise ValueError(f"precision={precision!r}; expected 'tf32', 'ieee' or 'bf16'")
    net, norm = params["net"], params["norm"]
    pose = _mlp_layers(net["pose_enc"], POSE_IN)
    ctrl = _mlp_layers(net["ctrl_enc"], POSE_IN)
    hid = config.hidden
    hp = _pow2(hid)
    chosen = launch_defaults(hp)
    block = chosen["block"] if block is None else int(block)
    num_warps = chosen["num_warps"] if num_warps is None else int(num_warps)
    hoist_controls = chosen["hoist_controls"] if hoist_controls is None else bool(hoist_controls)
    chunk = chosen["chunk"] if chunk is None else int(chunk)
    if block < 1 or block & (block - 1) or num_warps < 1 or num_warps & (num_warps - 1):
        raise ValueError(f"block={block}, num_warps={num_warps}: each must be a power of two")
    if chunk < 16 or chunk & (chunk - 1) or chunk > hp:
        raise ValueError(f"chunk={chunk}: a power of two from 16 to the padded hidden width {hp}")
    kernel = np.asarray(net["cell"]["gates"]["kernel"])
    bias = np.asarray(net["cell"]["gates"]["bias"])
    p, c = config.pose_features[-1], config.control_features[-1]
    rows = {"pose": kernel[:p], "ctrl": kernel[p : p + c], "hidden": kernel[p + c :]}
    widths = {"pose": pose[-1][0].shape[1], "ctrl": ctrl[-1][0].shape[1], "hidden": hp}
    gates = {}
    for name, w in rows.items():  # (in, 4, hp): gate g's columns padded to hp
        g = np.zeros((widths[name], 4, hp), np.float32)
        g[: w.shape[0], :, :hid] = w.reshape(w.shape[0], 4, hid)
        gates[name] = g.reshape(widths[name], 4 * hp)
    gb = np.zeros((1, 4, hp), np.float32)
    gb[0, :, :hid] = bias.reshape(4, hid)
    gb[0, 1, :hid] += 1.0  # the forget gate's constant +1
    heads = []
    for _j, name in enumerate(("head_x", "head_y", "head_theta")):
        d0 = net["heads"][name]["dense0"]
        k0 = np.asarray(d0["kernel"])
        f = _pow2(k0.shape[1])
        chained = _pad(k0[hid:], 2, f)  # rows for x (and y) of the chained inputs; unused rows zero
        layers = [(_pad(k0[:hid], hp, f), _pad(d0["bias"], 1, f), chained)]
        rest = {f"dense{i - 1}": net["heads"][name][f"dense{i}"] for i in range(1, len(net["heads"][name]))}
        width = f
        for i in range(len(rest)):
            k, b = np.asarray(rest[f"dense{i}"]["kernel"]), np.asarray(rest[f"dense{i}"]["bias"])
            if i == len(rest) - 1:  # the last layer (-> 1) as a row vector: multiply and sum
                layers.append((_pad(k.T, 1, width), _pad(b, 1, 1)))
            else:
                cols = _pow2(k.shape[1])
                layers.append((_pad(k, width, cols), _pad(b, 1, cols)))
                width = cols
        heads.append(layers)
    wdt = jnp.bfloat16 if precision == "bf16" else jnp.float32
    as_w = lambda a: jnp.asarray(a, wdt)
    as_v = lambda a: jnp.asarray(a, jnp.float32)
    # Pose statistics padded to POSE_IN columns (means 0, deviations 1 beyond the pose's three).
    stats = {k: as_v(_pad(norm[k], 1, POSE_IN)) for k in ("pose_mean", "delta_mean")}
    stats.update(
        {
            k: as_v(
                _pad(np.concatenate([np.asarray(norm[k], np.float32), np.ones(POSE_IN - 3, np.float32)]), 1, POSE_IN)
            )
            for k in ("pose_std", "delta_std")
        }
    )
    stats["ctrl_mean"], stats["ctrl_std"] = as_v(norm["ctrl_mean"]), as_v(norm["ctrl_std"])
    weights = {
        "pose": [(as_w(k), as_v(b)) for k, b in pose],
        "ctrl": [(as_w(k), as_v(b)) for k, b in ctrl],
        "gates": {k: as_w(v) for k, v in gates.items()},
        "gate_bias": as_v(gb.reshape(1, 4 * hp)),
        "heads": [[tuple(as_w(a) if a.shape[0] > 2 else as_v(a) for a in layer) for layer in head] for head in heads],
        "stats": stats,
    }
    return FusedLSTM(
        weights=weights,
        hidden=hid,
        hp=hp,
        precision=precision,
        block=block,
        num_warps=num_warps,
        interpret=default_interpret(interpret),
        hoist_controls=bool(hoist_controls),
        chunk=chunk,
    )


def rollout(fused: FusedLSTM, c0, h0, rel0, controls):
    # Measured on an H100 (experiments/bench_lstm_kernel.py, hidden 128, K=4096, H=30): XLA 2.03-2.33 ms;
    # bf16 1.07-1.28 ms at 16 x 4, 0.99 ms at 32 x 8 hoisted; TF32 2.4-26 ms (larger blocks spill).
    """Relative block poses ``(K, T, 3)`` of K rollouts from one LSTM state.

    ``c0, h0 (hidden,)``, ``rel0 (3,)``: the shared carry; ``controls (K, T, 2)`` raw (m/s, rad).
    K is padded to a multiple of ``fused.block``.
    """
    from jax.experimental import pallas as pl  # on use: Pallas loads only for a fused kernel

    hid, hp, precision, block = fused.hidden, fused.hp, fused.precision, fused.block
    k, t = controls.shape[0], controls.shape[1]
    kp = -(-k // block) * block
    s = fused.weights["stats"]
    u = (controls - s["ctrl_mean"]) / s["ctrl_std"]
    u = jnp.pad(jnp.swapaxes(u, 0, 1), ((0, 0), (0, kp - k), (0, POSE_IN - 2)))  # (T, Kp, 16)
    start = jnp.zeros((3, max(hp, POSE_IN)), jnp.float32)
    start = start.at[0, :hid].set(c0).at[1, :hid].set(h0).at[2, :3].set(rel0)
    leaves, treedef = jax.tree_util.tree_flatten(fused.weights)
    dot_dtype = jnp.bfloat16 if precision == "bf16" else jnp.float32
    dot_precision = jax.lax.Precision.HIGHEST if precision == "ieee" else jax.lax.Precision.DEFAULT
    hoist = fused.hoist_controls
    chunk = fused.chunk or hp
    n_chunks = hp // chunk

    def dot(a, w):
        return jnp.matmul(a.astype(dot_dtype), w, precision=dot_precision, preferred_element_type=jnp.float32)

    def mlp(x, layers):
        for kr, br in layers:
            x = jnp.maximum(dot(x, kr[...]) + br[...], 0.0)
        return x

    if hoist:  # (T, Kp, 4 hp) control gate pre-activations with the gate bias, as the kernel would add them
        w0 = fused.weights
        u = (dot(mlp(u, w0["ctrl"]), w0["gates"]["ctrl"]) + w0["gate_bias"]).astype(dot_dtype)

    def kernel(u_ref, start_ref, *refs):
        w_refs, out_ref = refs[:-1], refs[-1]
        w = jax.tree_util.tree_unflatten(treedef, list(w_refs))
        st = {k_: r[...] for k_, r in w["stats"].items()}
        col = jax.lax.broadcasted_iota(jnp.int32, (block, POSE_IN), 1)
        # The cell and hidden state as n_chunks pieces of (block, chunk): every product over them is a
        # sum of chunk-row products, so no weight tile is wider than chunk x chunk (at 256, whole products
        # spilled registers).
        c = tuple(
            jnp.broadcast_to(start_ref[pl.ds(0, 1), pl.ds(j * chunk, chunk)], (block, chunk)) for j in range(n_chunks)
        )
        h = tuple(
            jnp.broadcast_to(start_ref[pl.ds(1, 1), pl.ds(j * chunk, chunk)], (block, chunk)) for j in range(n_chunks)
        )
        rel = jnp.broadcast_to(start_ref[pl.ds(2, 1), pl.ds(0, POSE_IN)], (block, POSE_IN))

        def over_hidden(hh, w_ref, cols):
            """``hh @ w_ref[:, cols]`` with ``hh`` in chunks (rows of ``w_ref`` by chunk)."""
            return sum(dot(part, w_ref[pl.ds(j * chunk, chunk), cols]) for j, part in enumerate(hh))

        def head(hh, layers, chained):
            k0, b0, rows = layers[0]
            z = over_hidden(hh, k0, slice(None)) + b0[...]
            for j, prev in enumerate(chained):
                z = z + prev * rows[pl.ds(j, 1), :]
            z = jnp.maximum(z, 0.0) if len(layers) > 1 else z
            for i, (kr, br) in enumerate(layers[1:]):
                if i == len(layers) - 2:
                    return jnp.sum(z * kr[...].astype(jnp.float32), axis=1, keepdims=True) + br[...]
                z = jnp.maximum(dot(z, kr[...]) + br[...], 0.0)
            return jnp.sum(z, axis=1, keepdims=True)  # a single-layer head (width 1)

        def step(i, carry):
            c, h, rel = carry
            pf = mlp(jnp.where(col < 3, (rel - st["pose_mean"]) / st["pose_std"], 0.0), w["pose"])
            cf = None if hoist else mlp(u_ref[i], w["ctrl"])
            gw, gb = w["gates"], w["gate_bias"]

            def gate(g, j):  # gate g's pre-activation for hidden units j * chunk .. (j + 1) * chunk
                sl = pl.ds(g * hp + j * chunk, chunk)
                inputs = u_ref[i, :, sl].astype(jnp.float32) if hoist else dot(cf, gw["ctrl"][:, sl]) + gb[:, sl]
                return dot(pf, gw["pose"][:, sl]) + over_hidden(h, gw["hidden"], sl) + inputs

            sig = lambda z: 1.0 / (1.0 + jnp.exp(-z))
            c = tuple(sig(gate(1, j)) * c[j] + sig(gate(0, j)) * jnp.tanh(gate(2, j)) for j in range(n_chunks))
            h = tuple(sig(gate(3, j)) * jnp.tanh(c[j]) for j in range(n_chunks))
            x = head(h, w["heads"][0], [])
            y = head(h, w["heads"][1], [x])
            th = head(h, w["heads"][2], [x, y])
            delta_n = jnp.where(col == 0, x, jnp.where(col == 1, y, jnp.where(col == 2, th, 0.0)))
            new = rel + delta_n * st["delta_std"] + st["delta_mean"]
            wrapped = wrap_angle(new)
            rel = jnp.where(col == 2, wrapped, jnp.where(col < 3, new, 0.0))
            out_ref[i] = rel
            return c, h, rel

        jax.lax.fori_loop(0, t, step, (c, h, rel))

    full = lambda a: pl.BlockSpec(a.shape, lambda j, nd=a.ndim: (0,) * nd)
    width = u.shape[-1]  # 16 controls, or 4 hp hoisted pre-activations
    in_specs = [pl.BlockSpec((t, block, width), lambda j: (0, j, 0)), full(start)] + [full(a) for a in leaves]
    call = launch(
        kernel,
        (kp // block,),
        in_specs,
        pl.BlockSpec((t, block, POSE_IN), lambda j: (0, j, 0)),
        jax.ShapeDtypeStruct((t, kp, POSE_IN), jnp.float32),
        fused.num_warps,
        fused.interpret,
    )
    out = call(u, start, *leaves)
    return jnp.swapaxes(out[:, :k, :3], 0, 1)
