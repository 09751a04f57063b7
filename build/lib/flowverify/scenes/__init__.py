"""The built-in benchmark: instance-detection worlds with one-shot object splits."""
