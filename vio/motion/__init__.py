"""Motion models of the lecture: interpolation, extrapolation, latency compensation, splines."""
