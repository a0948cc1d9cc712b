"""Names shared across the package: the observation dict that every policy takes.

An observation is a plain dict:
  obs[IMAGES]      -> {camera name: HxWx3 uint8 numpy array, upright}
  obs[INSTRUCTION] -> str, the task in natural language
  obs[STATE]       -> optional 1-D float array (proprioception)
"""

IMAGES = "images"
INSTRUCTION = "instruction"
STATE = "state"

CONFIG_FILE = "vla0_config.json"  # inside every checkpoint folder
