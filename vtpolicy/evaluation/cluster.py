"""``vtpolicy eval --ray``: the episodes of each (task, object, lighting) group as one Ray task.

A task opens the policy itself from its run directory (``vtpolicy.load``: safetensors and JSON, on a
file system the nodes share) or, for ``scripted`` and a user's own in-memory policy, receives it from
the driver; it runs its group's episodes with :func:`vtpolicy.evaluation.rollout.run` in its own
vector environments and returns them. Every episode's initial state comes from its reset seed, so the
results equal a one-machine evaluation's episode for episode (tests/test_eval.py). Videos are written
by one-machine evaluations only.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict

from vtpolicy.evaluation.rollout import Episode, Job, RolloutOptions, run


def _group(policy, spec: str | None, device: str, jobs: list[Job], opts: RolloutOptions) -> list[Episode]:
    if spec is not None:
        from vtpolicy.evaluation.policies import open_policy

        policy = open_policy(spec, device)
    return run(policy, jobs, opts)


@contextlib.contextmanager
def cluster(address: str | None = None):
    """Ray for the block: the cluster at ``address``, or a local one started (and stopped) here; a
    cluster this process already joined is used as it is."""
    try:
        import ray
    except ImportError as exc:
        raise ValueError(f"--ray needs Ray ({exc}); pip install 'ray>=2.40' (or the vtdex[scale] extra)") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def run_ray(policy, jobs: list[Job], opts: RolloutOptions, progress=None, address: str | None = None,
            device: str = "cpu") -> list[Episode]:
    """:func:`~vtpolicy.evaluation.rollout.run` with each group of episodes a Ray task (on the cluster
    at ``address``, or a local one started for the call); results in the order of ``jobs``."""
    import ray

    if opts.video_dir is not None:
        raise ValueError("--video is written by a one-machine evaluation; leave out --ray for videos")
    with cluster(address):
        path = getattr(policy, "path", None)
        spec = "scripted" if policy.name == "scripted" else (str(path) if path is not None else None)
        shipped = None if spec is not None else policy
        task = ray.remote(num_cpus=1, max_retries=2)(_group)
        groups: dict[tuple, list[int]] = defaultdict(list)
        for i, job in enumerate(jobs):
            groups[(job.task, job.object, job.lighting)].append(i)
        refs = {task.remote(shipped, spec, device, [jobs[i] for i in idx], opts): idx for idx in groups.values()}
        results: list[Episode | None] = [None] * len(jobs)
        waiting = list(refs)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            idx = refs[done[0]]
            for i, ep in zip(idx, ray.get(done[0])):
                ep.policy = policy.name  # the driver's name for it (a task may have loaded it by its resolved path)
                results[i] = ep
            if progress is not None:
                progress(len(idx))
        return results  # type: ignore[return-value]
