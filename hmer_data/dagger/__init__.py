"""Interactive imitation (DAgger): the demonstrator labels the states the learned experts reach (``hmer-dagger``)."""
