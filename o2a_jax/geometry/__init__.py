"""o2a_jax.geometry"""
