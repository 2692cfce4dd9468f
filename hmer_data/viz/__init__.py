"""Visualisation of hmer-collect datasets in Rerun (``hmer-viz``)."""

from hmer_data.viz.replay import Episode, VizError, load_episode, replay

__all__ = ["Episode", "VizError", "load_episode", "replay"]
