"""Embedded synthetic reference-query pair generator (the default training / evaluation data).

Modules: `config` (SyntheticConfig), `objects` (procedural objects and their BOP models_info),
`scenes` (clutter, cameras, rendering a view), `generator` (SyntheticPairSource), `bop_export`
(write_bop_dataset). Import from the modules; this package imports nothing so that
`o2a_jax.data.config` can import `config` alone.
"""
