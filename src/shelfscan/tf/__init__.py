from shelfscan.tf.buffer import TfBuffer

__all__ = ["TfBuffer"]
