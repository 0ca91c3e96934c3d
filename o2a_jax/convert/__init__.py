"""o2a_jax.convert"""
