"""o2a_jax.data"""
