"""Correspondences between templates and detection crops: FlowMatchNet (learned) and SIFT."""
