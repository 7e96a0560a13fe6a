"""cavr_jax: the category-agnostic rearrangement agent (sees observations only).

This package never imports ``envs``, ``train`` or ``eval``.
"""
