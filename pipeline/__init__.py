"""Floor 3: the CLI, config, workspace, executors and progress. The only floor that talks to terminals."""

__version__ = "0.1.0"
