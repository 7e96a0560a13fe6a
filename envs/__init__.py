"""envs: the simulator (procedural rooms, tasks, MJX physics, rendering, RoomR metrics).

The only package that knows the ground truth. Never imports ``train`` or ``eval``.
"""
