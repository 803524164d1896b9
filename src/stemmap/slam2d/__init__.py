"""Forest-machine SLAM from a 2D laser (issue 5): trunk echoes per scan (``echoes``)."""
