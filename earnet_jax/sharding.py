"""Data parallelism over a one-axis device mesh: batches split on 'data', state replicated."""

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def initialize_distributed(enabled, coordinator_address="", num_processes=0, process_id=-1):
    """`jax.distributed.initialize` for multi-host runs; a no-op when `enabled` is False.

    With the defaults the cluster is detected (SLURM, Open MPI, Kubernetes,
    Cloud TPU pods); `coordinator_address` ("host:port" of process 0),
    `num_processes` and `process_id` set it by hand (e.g. several processes on
    one machine). Must run before anything touches a device.
    """
    if not enabled:
        return
    kwargs = {}
    if coordinator_address:
        kwargs["coordinator_address"] = coordinator_address
    if num_processes > 0:
        kwargs["num_processes"] = num_processes
    if process_id >= 0:
        kwargs["process_id"] = process_id
    jax.distributed.initialize(**kwargs)


def make_mesh():
    """Mesh over every device of every process, one axis named 'data'."""
    return Mesh(np.asarray(jax.devices()), (DATA_AXIS,))


def batch_sharding(mesh):
    """Leading (batch) dimension split over the 'data' axis."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated_sharding(mesh):
    return NamedSharding(mesh, P())


def per_process_batch_size(global_batch_size, mesh):
    """This process's share of a global batch; the global batch must split evenly over devices."""
    num_devices = mesh.devices.size
    if global_batch_size % num_devices:
        raise ValueError(f"global batch size {global_batch_size} is not a multiple of the "
                         f"{num_devices} devices")
    return global_batch_size // jax.process_count()


def global_batch(local_batch, mesh):
    """Process-local numpy batch (pytree of `[B_local, ...]`) -> global arrays `[B_global, ...]`
    sharded over 'data'."""
    sharding = batch_sharding(mesh)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), local_batch)


def replicate(tree, mesh):
    """Places every leaf of `tree` on all devices of `mesh`."""
    return jax.device_put(tree, replicated_sharding(mesh))
