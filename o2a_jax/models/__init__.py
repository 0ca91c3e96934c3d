"""o2a_jax.models"""
