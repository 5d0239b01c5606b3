"""ugrt.datasets: the phantom world with ground truth, and session-format I/O."""
