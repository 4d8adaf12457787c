"""peopleflow: people tracks and events from 2D laser range finders."""

__version__ = "0.1.0"
