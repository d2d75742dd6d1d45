"""The three tasks of the paper (imported as ``wtfg.tasks``)."""
