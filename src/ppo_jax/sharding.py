"""Spreading a run over devices with JAX's own sharding (sharded `jit`, no `pmap`).

The environments (and everything shaped by them) are split along a 1-D mesh axis named
`"devices"`; parameters, optimizer state and statistics are replicated. The update step is
the single-device program with sharding annotations: XLA partitions the rollout so each
device steps its own environments, and keeps every minibatch split over the devices, so the
gradient of a minibatch is computed where its samples live and all-reduced. Random numbers
are drawn with partitionable threefry, so the learning math (the sampled actions, the shuffle
order, the minibatches) is the same on any number of devices with the same total batch, up to
float reduction order.

Several hosts: call `maybe_initialize_distributed()` first (it runs
`jax.distributed.initialize()` when the usual coordinator variables are set); the mesh then
spans every process's devices, and only process 0 writes logs and checkpoint folders.
Where the processes must act together on the host (a folder checked before process 0
writes to it, a checkpoint every process can read, a stop asked of one of them),
`barrier` and `all_processes` make them wait for each other and agree, and `Agreement`
agrees on a flag asked at every iteration (a stop) through the distributed runtime's
key-value store, on the host alone; in a one-process run all three cost nothing.
"""

from __future__ import annotations

import itertools
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "devices"
# Fields of TrainState whose leading axis is the environment batch.
BATCHED_FIELDS = ("env_state", "discounted_return")
_COORDINATOR_VARIABLES = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def maybe_initialize_distributed() -> bool:
    """`jax.distributed.initialize()` when a coordinator is configured; True if it ran.

    Reads JAX_COORDINATOR_ADDRESS (or COORDINATOR_ADDRESS), JAX_NUM_PROCESSES and
    JAX_PROCESS_ID; on managed clusters (SLURM, ...) JAX detects these itself when
    initialize() is called with no arguments.

    Raises:
      ValueError: naming the variable, where one is malformed (an address without a port,
        a count that is not a positive integer, a process id out of range).
      RuntimeError: one line, where the runtime cannot be joined.
    """
    variable = next((v for v in _COORDINATOR_VARIABLES if v in os.environ), None)
    if variable is None:
        return False
    address = os.environ[variable]
    host, colon, port = address.rpartition(":")
    if not (colon and host and port.isdigit()):
        raise ValueError(f"{variable}: expected HOST:PORT of the coordinator (process 0), "
                         f"got {address!r}")
    kwargs: dict[str, Any] = {"coordinator_address": address}
    count = _environment_int("JAX_NUM_PROCESSES", minimum=1)
    index = _environment_int("JAX_PROCESS_ID", minimum=0)
    if count is not None:
        kwargs["num_processes"] = count
    if index is not None:
        kwargs["process_id"] = index
    if count is not None and index is not None and index >= count:
        raise ValueError(f"JAX_PROCESS_ID: {index} is not below JAX_NUM_PROCESSES={count} "
                         "(the processes are numbered from 0)")
    try:
        jax.distributed.initialize(**kwargs)
    except Exception as error:  # the runtime's own errors are long and deep inside JAX
        lines = str(error).strip().splitlines()
        raise RuntimeError(f"could not join JAX's distributed runtime at {address!r}: "
                           f"{lines[0] if lines else type(error).__name__}") from error
    return True


def _environment_int(name: str, minimum: int) -> int | None:
    """The integer in the environment variable `name` (None where unset); ValueError naming
    the variable where it is not an integer of at least `minimum`."""
    text = os.environ.get(name)
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{name}: expected an integer, got {text!r}") from None
    if value < minimum:
        raise ValueError(f"{name}: must be at least {minimum}, got {value}")
    return value


def barrier(name: str) -> None:
    """Waits until every process has reached the barrier `name` (the same name on all);
    returns at once in a one-process run."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def all_processes(flag: bool) -> bool:
    """Whether `flag` is true on every process (each passes its own): all of them get the
    same answer. In a one-process run, `flag` itself. A collective: every process must
    call it, in the same order."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.all(multihost_utils.process_allgather(np.asarray(bool(flag)))))


_AGREEMENTS = itertools.count()  # every process makes the same Agreements in the same order


class Agreement:
    """Whether any process raised its flag, agreed at every check without waiting for the
    devices: `agreement(flag, lag)` publishes this process's flag for this check in the
    distributed runtime's key-value store and answers whether any process's flag was up at
    the check `lag` checks back (0: this one), the same answer on every process. With
    `lag=1` the flags asked for are in the store already unless a host runs a whole check
    behind, so the check seldom waits; `all_processes`, a device collective, would queue
    behind the iteration just dispatched and hold the host until it ends. In a one-process
    run: the flag itself, at once.

    Every process makes its Agreements in the same order and calls each the same number of
    times with the same lags, 0 or 1 (the keys are numbered by both). A process deletes its
    key four checks later: at check k it has read every process's key of check k-2, so each
    other process is at check k-2 or later and may still be reading keys of check k-3, never
    older ones. (Deleting at k-3 let a host that read late wait forever on a deleted key.)"""

    def __init__(self, timeout_s: float = 600.0):
        from jax._src import distributed

        self._client = distributed.global_state.client if jax.process_count() > 1 else None
        self._prefix = f"ppo_jax/agreement/{next(_AGREEMENTS)}"
        self._checks = 0
        self._timeout_ms = int(timeout_s * 1000)

    def __call__(self, flag: bool, lag: int = 1) -> bool:
        if lag not in (0, 1):
            raise ValueError(f"agreement: lag must be 0 or 1, got {lag!r}")
        if self._client is None:  # one process: the flag itself
            return not all_processes(not flag)
        check, self._checks = self._checks, self._checks + 1
        me = jax.process_index()
        self._client.key_value_set(f"{self._prefix}/{check}/{me}", "1" if flag else "0")
        if check >= 4:
            self._client.key_value_delete(f"{self._prefix}/{check - 4}/{me}")
        asked = check - lag
        if asked < 0:
            return False
        raised = False
        for process in range(jax.process_count()):
            try:
                value = self._client.blocking_key_value_get(
                    f"{self._prefix}/{asked}/{process}", self._timeout_ms)
            except Exception as error:  # noqa: BLE001 - the runtime's own error types
                raise RuntimeError(f"agreement: process {process} gave no answer for check "
                                   f"{asked} within {self._timeout_ms / 1000:.0f} s "
                                   f"({str(error).strip().splitlines()[0]})") from None
            raised = raised or value == "1"
        return raised


def make_mesh(devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first `devices` devices (default: all of them, every host)."""
    available = jax.devices()
    count = len(available) if devices is None else devices
    if count > len(available):
        raise ValueError(f"devices: asked for {count} devices but only {len(available)} "
                         f"are available ({available[0].platform})")
    return Mesh(available[:count], (AXIS,))


def resolve_mesh(config: Any) -> Mesh | None:
    """The mesh a config asks for (`config.devices`, default all), or None for one device."""
    count = config.devices or jax.device_count()
    return None if count == 1 else make_mesh(count)


def check_divisible(num_envs: int, mesh: Mesh) -> None:
    if num_envs % mesh.size:
        raise ValueError(f"num_envs: {num_envs} environments do not split evenly over "
                         f"{mesh.size} devices")


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Splits array axis `axis` over the devices."""
    return NamedSharding(mesh, PartitionSpec(*([None] * axis), AXIS))


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """Shardings for a TrainState (or its abstract shape): batched fields split, rest copied."""
    def for_field(name: str, value: Any) -> Any:
        sharding = batch_sharding(mesh) if name in BATCHED_FIELDS else replicated(mesh)
        return jax.tree.map(lambda _: sharding, value)

    return state.replace(**{name: for_field(name, getattr(state, name))
                            for name in state.__dataclass_fields__})


def constrain_batch(tree: Any, mesh: Mesh | None, axis: int = 0) -> Any:
    """Asks XLA to keep `axis` of every leaf split over the devices (no-op without a mesh)."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, batch_sharding(mesh, axis))


def shard_sweep(mesh: Mesh, *trees: Any) -> tuple[Any, ...]:
    """Places sweep inputs (keys, Hyperparams) with their leading sweep axis split."""
    sharding = batch_sharding(mesh)
    for tree in trees:
        for leaf in jax.tree.leaves(tree):
            if leaf.shape[0] % mesh.size:
                raise ValueError(f"devices: a sweep of {leaf.shape[0]} runs does not split "
                                 f"evenly over {mesh.size} devices")
    return tuple(jax.device_put(tree, sharding) for tree in trees)
