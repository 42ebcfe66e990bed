"""The exit codes of every agentd process, one meaning each (README "Exit codes" is checked
against this table by tests/test_exit_codes.py)."""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """(launcher; agent process; observer process) where each applies."""

    OK = 0                     # consensus reached | finished, end confirmed | recording complete
    NOT_REACHED = 1            # the run completed, consensus not reached (`simulate` too)
    BAD_INPUT = 2              # bad input, nothing was started (every process)
    CHILD_FAILED = 3           # launcher: a child failed, or the recording is suspect
    RUN_FAILED = 4             # `simulate`: non-finite state; agent: the run failed
    END_TIMEOUT = 5            # agent: the end was not confirmed in time
    RECORDING_INCOMPLETE = 6   # observer: the recording is incomplete
    RECORDING_SUSPECT = 7      # observer: complete, but telemetry differing from it arrived
    DISK = 8                   # agent: run directory unwritable (restarts on) or every
                               # checkpoint corrupt; observer: the recording cannot be written
    START_TIMEOUT = 9          # agent: the start barrier timed out
    INTERRUPTED = 130          # stopped by a signal (every process)


NOT_RESTARTED = frozenset({ExitCode.BAD_INPUT, ExitCode.START_TIMEOUT, ExitCode.END_TIMEOUT,
                           ExitCode.DISK})
"""Exit codes a restart cannot mend: bad input, nobody at the start barrier, the end not
confirmed (its neighbours or the observer are gone), a run directory it cannot write."""

# What the README's table says each code means, per process (launcher, agent, observer).
MEANINGS: dict[ExitCode, tuple[str, str, str]] = {
    ExitCode.OK: ("consensus reached (or, on a host that ran only part of a split run and "
                  "has no summary, its processes succeeded)", "finished, end confirmed",
                  "recording complete"),
    ExitCode.NOT_REACHED: ("run completed, consensus not reached (`simulate` too)", "", ""),
    ExitCode.BAD_INPUT: ("bad input (topology, override, path, Zenoh config); nothing was "
                         "started", "same", "same"),
    ExitCode.CHILD_FAILED: ("a child process failed (its name and code are printed), or the "
                            "recording is suspect (`status = suspect`)", "", ""),
    ExitCode.RUN_FAILED: ("`simulate`: the state became non-finite or a law raised; "
                          "`sweep`: a grid point did",
                          "run failed (a neighbour left or stalled, state became non-finite, "
                          "a law raised, conflicting stage values)", ""),
    ExitCode.END_TIMEOUT: ("", "end not confirmed in time", ""),
    ExitCode.RECORDING_INCOMPLETE: ("", "", "recording incomplete"),
    ExitCode.RECORDING_SUSPECT: ("", "", "recording complete but suspect: telemetry that "
                                 "differs from what it recorded arrived for recorded steps"),
    ExitCode.DISK: ("", "the run directory cannot be written while restarts need "
                        "checkpoints, or every checkpoint is corrupt (not restarted)",
                    "the recording cannot be written (a full disk)"),
    ExitCode.START_TIMEOUT: ("", "start barrier timed out", ""),
    ExitCode.INTERRUPTED: ("interrupted", "stopped by signal", "stopped by signal"),
}


def readme_table() -> str:
    """The README's exit-code table, from MEANINGS."""
    lines = ["| code | launcher | agent process | observer process |", "|---|---|---|---|"]
    lines += [f"| {int(code)} | " + " | ".join(MEANINGS[code]) + " |" for code in ExitCode]
    return "\n".join(lines)
