"""o2a_jax.nn"""
