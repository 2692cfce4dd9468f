"""The Semantic Task Planner, the observation pipeline and the rule-based demonstrator."""


def __getattr__(name: str):
    # Imported on first use: the planner's modules import the env, which most importers of this
    # package's submodules do not need yet.
    if name in ("demonstrator_action", "demonstrator_decision", "demonstrator_manoeuvre", "demonstrator_status"):
        from hmer_data.planner import demonstrator

        return getattr(demonstrator, name)
    raise AttributeError(name)
