"""imseg-jax: monocular instance motion segmentation (InstanceMotSeg) in JAX/Flax."""

__version__ = '0.1.0'
