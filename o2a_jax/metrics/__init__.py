"""o2a_jax.metrics"""
