"""A tiny PointNet++ configuration shared by the encoder tests (fast to compile)."""

from cavr_jax.pointnet2 import EncoderConfig, SetAbstractionConfig

TINY = EncoderConfig(
    num_points=32,
    sa1=SetAbstractionConfig(num_centres=8, radius=0.5, k=4, widths=(8, 8)),
    sa2=SetAbstractionConfig(num_centres=4, radius=1.0, k=4, widths=(8,)),
    global_widths=(16,),
    head_widths=(16,),
    embed_dim=8,
)
