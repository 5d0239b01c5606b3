"""ugrt.localize: the end-to-end pipeline, uncertainty, evaluation and the command line."""
