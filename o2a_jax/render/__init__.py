"""o2a_jax.render"""
