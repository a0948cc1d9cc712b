"""vla0: any vision-language model as a robot policy, by the VLA-0 recipe (actions as text)."""

__version__ = "0.2.0"

from vla0 import moved  # noqa: E402

moved.install()  # the 0.1 names (vla0.codec, vla0.server, ...) import, with a warning, until vla0 0.3
