"""Training of FlowMatchNet: stage-1 pairs from real photos, the loss, and the resumable loop."""
