"""The job machinery under the commands: the phases of a tracked run, a group job's files,
resume and branch, how a run ends (signals, the guard, the run dir lock), the error exit."""
