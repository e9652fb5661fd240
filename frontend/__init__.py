"""OpenCV feature-tracking front end: images -> :class:`vio.types.FrameTracks`. Knows nothing of filters."""
