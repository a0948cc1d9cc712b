"""vla0: any vision-language model as a robot policy, by the VLA-0 recipe (actions as text)."""

__version__ = "0.1.0"
