"""shelfscan: reconstruct a shelf compartment's front-side distance map from depth images and tf."""

__version__ = "0.1.0"
