"""Errors by kind. Each kind has one handling everywhere; the package imports nothing else here.

=====================  ==========================================================  ============
kind                   handling                                                    CLI exit
=====================  ==========================================================  ============
:class:`InputError`    bad config or bad input data; the message names the file,   2
                       field and value; nothing has run
:class:`SimulatorError`  the simulator crashed or hung: the rollout actor restarts  (recorded)
                       it and retries the episode, then records ``infra_error``
:class:`EndpointError`   the agent's model endpoint failed past its retries, or    (recorded)
                       the budget is spent: ``infra_error`` at once, no restart
:class:`JobFailed`     a job started and cannot go on (no simulator build on this  1
                       machine, a training that diverged); the message says what
                       was kept
:class:`FolderBusy`    another job runs in the same output folder: named (pid,     1
                       host, command); nothing was started or deleted
:class:`CacheCorrupt`  a shared cache entry fails its check (a truncated or         1
                       missing file, another identity): named with the command
                       that rebuilds it; nothing was read from it
PlannerGaveUp          the expert planner could not solve a task: it is dropped     (counted)
                       (so is an exception raised inside the planner's own code)
:class:`TooManyDropped`  the planner dropped more than ``planner.max_dropped_share``  1
                       of a split's tasks: the count and the first reasons; the
                       episodes so far are kept
anything else          a bug: the job stops with the traceback                     1
=====================  ==========================================================  ============

Infrastructure errors (the two recorded kinds) are never an agent's task failure.
"""


class InputError(ValueError):
    """Bad config or bad input data, named by file, field and value."""


class InfraError(RuntimeError):
    """An episode could not be run for reasons outside the agent: recorded as ``infra_error``."""


class SimulatorError(InfraError):
    """The simulator crashed, hung or lost its connection: restart it and retry the episode."""


class EndpointError(InfraError):
    """The agent's model endpoint failed past its own retries (or refused, or the budget is spent):
    retrying the episode on a fresh simulator cannot help."""


class PlannerGaveUp(RuntimeError):
    """The expert planner could not solve this task: the task is dropped from the memory (counted)."""


class JobFailed(RuntimeError):
    """A job started and failed; its message says why and what was kept."""


class SimulatorUnavailable(JobFailed):
    """The simulator cannot start on this machine at all (no build, no display): a setup problem
    that retries cannot fix, so jobs stop with this message instead of recording infra errors."""


class CacheCorrupt(JobFailed):
    """A published cache entry (:mod:`mart_dist.cache`) fails its check: a missing or truncated
    file, another identity. Nothing was read from it; the message names it and its rebuild."""


class TooManyDropped(JobFailed):
    """The expert planner dropped more of a split's tasks than ``planner.max_dropped_share``
    allows: a broken planner must not leave a silently thin memory."""


class FolderBusy(JobFailed):
    """Another job is running in this output folder (two writers would mix their outputs)."""
