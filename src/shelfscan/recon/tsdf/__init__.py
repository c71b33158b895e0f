"""The TSDF volume and the operations over it: integration, raycast, surface points."""
