"""Tracking a frame against the model: preprocessing, ICP (KinectFusion solver), the prior solver."""
