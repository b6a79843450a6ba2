"""The car link of pushjax: UDP protocol, car-side receiver and watchdog, actuator adapters, and the
onboard control loop.

Layering: everything the car runs (``protocol``, ``keys``, ``limits``, ``receiver``, ``adapters``,
``car``, ``simulator``, ``sender``, ``fault_proxy``, and ``vesc_guard``, the serial VESC adapter's
guard process) imports only the standard library and numpy
(the MuJoCo adapter and simulator add ``mujoco``). None of it imports JAX or pushjax. The control loop
(``control_loop``, ``controllers``, ``mpc_controller``, ``poses``, and ``mocap``, its motion-capture
sources) sits above pushjax and is the only
place a pushjax MPC controller is built (``mpc_controller``, imported only for an ``mpc_*`` controller);
its per-cycle log format is :mod:`pushjax.cyclelog`, which pushjax's metrics read too. The simulator
stands in for the car's hardware (its simulated VESC, ``sim_vesc``, and its NatNet stream,
``mocap.natnet_server``, standard library both), and ``rehearsal`` runs every process of the field
on one machine against roscore. This package module imports nothing, so ``import hardware.car``
stays light.
"""
