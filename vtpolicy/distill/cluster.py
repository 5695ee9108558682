"""DAgger rollouts on Ray: each task's episodes of a round as one Ray task (``vtpolicy distill --ray``).

The student and the experts go to the tasks as objects (Ray's object store, within this run's own
processes; nothing is read from an untrusted file); an encoder goes as its handle
(:class:`vtmae.checkpoint.EncoderRef`: path, sha256, config), from which each task loads the checkpoint
(on a file system the nodes share, as ``eval --ray``'s policy runs) without hashing it again. Each Ray task makes its own vector environments
and returns its episodes (frames with their JPEGs, the experts' labels); the driver writes the round's
store from them in task order, so the store equals the one a one-machine round writes
(tests/test_distill.py). Progress is reported per finished task.
"""

from __future__ import annotations

from collections.abc import Callable


def task_episodes_ray(task_episodes: Callable, student, experts: dict, tasks: list[str], args: tuple,
                      progress: Callable[[int], None] | None, address: str | None):
    """The episodes of each of ``tasks`` by ``task_episodes`` (:func:`vtpolicy.distill.collect.task_episodes`,
    passed in so that this module never imports the one that calls it; ``args`` as it takes them after the
    task), yielded in the order of ``tasks``."""
    import ray

    from vtpolicy.evaluation.cluster import cluster

    with cluster(address):
        run = ray.remote(num_cpus=1, max_retries=2)(task_episodes)
        student_ref = ray.put(student)
        refs = [run.remote(student_ref, experts[t], t, *args) for t in tasks]
        for ref in refs:
            eps = ray.get(ref)
            if progress is not None:
                progress(sum(len(e.frames) for e in eps))
            yield eps
