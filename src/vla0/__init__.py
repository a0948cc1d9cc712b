"""vla0: any vision-language model as a robot policy, by the VLA-0 recipe (actions as text)."""

__version__ = "0.1.0"

from vla0 import moved  # noqa: E402

moved.install()  # vla0 0.1's module names (vla0.codec, vla0.server, ...) still import, with a warning
