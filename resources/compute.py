"""Where compute-heavy steps may run: the Dask resource requirement of GPU steps.

Training and policy rollouts (SmolVLM2 inference) carry :data:`GPU_STEP_TAGS`. dagster-dask reads
the tag and submits the step with ``resources={"GPU": 1}``, so on a Dask cluster it runs only on
a worker started with ``--resources GPU=1``; other executors ignore it. On a cluster of CPU-only
workers set ``FREE_COMPLIANCE_GPU_STEPS=cpu`` to let those steps run anywhere.
"""

import json
import os

#: dagster-dask's op tag key (``dagster_dask.executor.DASK_RESOURCE_REQUIREMENTS_KEY``).
DASK_RESOURCE_REQUIREMENTS_KEY = "dagster-dask/resource_requirements"
GPU_STEPS_ENV = "FREE_COMPLIANCE_GPU_STEPS"


def gpu_step_tags() -> dict[str, str]:
    """Op tags of a step that needs a GPU: ``{}`` when ``FREE_COMPLIANCE_GPU_STEPS=cpu``."""
    mode = os.environ.get(GPU_STEPS_ENV, "gpu")
    if mode == "cpu":
        return {}
    if mode != "gpu":
        raise ValueError(f"{GPU_STEPS_ENV}: expected 'gpu' or 'cpu', found {mode!r}")
    return {DASK_RESOURCE_REQUIREMENTS_KEY: json.dumps({"GPU": 1})}


GPU_STEP_TAGS = gpu_step_tags()

CONCURRENCY_ENV = "FREE_COMPLIANCE_CONCURRENCY"


def default_concurrency() -> int:
    """Steps (and partition runs) at once: ``$FREE_COMPLIANCE_CONCURRENCY``, else the cores this process may use."""
    raw = os.environ.get(CONCURRENCY_ENV)
    if raw is None or raw == "":
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # not Linux
            return max(1, os.cpu_count() or 1)
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{CONCURRENCY_ENV}: expected a positive integer, found {raw!r}")
    return n


def torch_threads_per_step(concurrency: int | None = None) -> int:
    """Intra-op threads of one torch step when ``concurrency`` steps share this machine's cores."""
    cores = max(1, os.cpu_count() or 1)
    return max(1, cores // (concurrency or default_concurrency()))


def limit_torch_threads() -> int:
    """Set torch's intra-op threads to :func:`torch_threads_per_step` (two trainings at once do not
    oversubscribe the cores); returns the number set."""
    import torch

    n = torch_threads_per_step()
    torch.set_num_threads(n)
    return n


def limit_render_threads() -> int:
    """Mesa's CPU rasterizer (llvmpipe) threads for this step's renderers, set before the first
    OpenGL context: :func:`torch_threads_per_step` of them unless ``LP_NUM_THREADS`` is set.
    Small policy frames gain nothing from more, and steps side by side would oversubscribe the
    cores (each also runs torch). Returns the number in effect."""
    os.environ.setdefault("LP_NUM_THREADS", str(torch_threads_per_step()))
    return int(os.environ["LP_NUM_THREADS"])

