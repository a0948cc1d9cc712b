"""``VLA0Policy``: vla0's model behind LeRobot's policy interface.

  forward(batch) -> (loss, info)       vla0's cross-entropy on the action text (lerobot-train)
  predict_action_chunk(batch) -> [B, H, D]   one constrained greedy decode per sample
  select_action(batch) -> [B, D]       one vla0 episode stream per sample (``vla0.policy.stream``)
  reset()                              a new episode: clears the ensembling of every sample

Acting is vla0's own episode stream, the one ``Policy.act``, ``vla0 serve`` and ``vla0 eval
--num-envs`` run: the samples whose queue ran dry share one batched decode that asks only for the
timesteps they will execute (``Policy.act_steps``). A trained folder loads through
``Policy.from_pretrained`` on the config's device, so ``lerobot-eval`` acts in the dtype ``vla0
eval`` does; ``lerobot-train`` (which passes the dataset) fine-tunes float32 weights.

A policy folder is LeRobot's layout with the vla0 checkpoint inside it:

  DIR/config.json                  VLA0Config (LeRobot's; the VLM's own config.json would collide)
  DIR/policy_{pre,post}processor*  LeRobot's processor pipelines
  DIR/vla0/                        a complete vla0 checkpoint (weights, processor, vla0_config.json):
                                   `vla0 serve --policy DIR/vla0` and `vla0 eval ... --policy DIR/vla0` use it

With ``server_url`` set the policy holds no model: each sample of the batch is one
connection to a ``vla0 serve`` server (``vla0.serve.client.PolicyClient``), which ensembles
server-side, per connection. The connections are asked at once (one thread each), so the
server batches them into one model call as it does any concurrent clients.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_vla0.configuration_vla0 import VLA0Config
from lerobot_policy_vla0.observations_vla0 import target_actions, to_observations, to_wire
from vla0.keys import INSTRUCTION
from vla0.model.vlm import VLA0Model
from vla0.policy.local import Policy
from vla0.policy.stream import EpisodeStream, refill

CHECKPOINT_DIR = "vla0"  # the vla0 checkpoint inside a LeRobot policy folder
logger = logging.getLogger(__name__)


def _stat(stats: dict | None, key: str, which: str):
    value = ((stats or {}).get(key) or {}).get(which)
    return None if value is None else np.asarray(torch.as_tensor(value).cpu(), np.float64).reshape(-1)


def action_range(stats: dict | None, allow_constant_dims: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension min/max of the dataset's actions (LeRobot's meta/stats.json), as the codec wants them.

    A constant dimension is refused, or widened by 1 on each side: the rule of ``vla0.train.dataset.open_dataset``."""
    low, high = _stat(stats, ACTION, "min"), _stat(stats, ACTION, "max")
    if low is None or high is None:
        raise ValueError("vla0 needs the dataset's action statistics (min/max of 'action') to build its codec")
    flat = np.flatnonzero(high <= low)
    if flat.size and not allow_constant_dims:
        raise ValueError(f"action dimension(s) {flat.tolist()} are constant ({low[flat].tolist()}): vla0 maps each "
                         "dimension's min..max to 0..B, so a constant one cannot be encoded; pass "
                         "--policy.allow_constant_dims=true to give it the range value +- 1")  # fmt: skip
    low[flat] -= 1.0
    high[flat] += 1.0
    return low, high


class VLA0Policy(PreTrainedPolicy):
    config_class = VLA0Config
    name = "vla0"

    def __init__(self, config: VLA0Config, dataset_stats: dict | None = None, dataset_meta=None,
                 checkpoint: str | Path | None = None):  # fmt: skip
        super().__init__(config)
        config.validate_features()
        self.model: VLA0Model | None = None
        self.vlm = None
        self._local: Policy | None = None
        if not config.server_url:  # else: no model here, one PolicyClient per sample (see _clients_for)
            if checkpoint is not None:  # a trained policy: its own config and weights
                # acting (lerobot-eval, lerobot-rollout): vla0's own device and dtype choice, so both evaluators
                # score the same numbers; lerobot-train passes its dataset and fine-tunes float32 weights (its
                # mixed precision casts the compute), as it trains a fresh policy
                dtype = torch.float32 if dataset_meta is not None else None
                self._local = Policy.from_pretrained(checkpoint, config.ensemble(), device=config.device, dtype=dtype)
                self.model = self._local.model
                config.adopt(self.model.config)
                self.model.config.ensemble = config.ensemble()
            else:  # a fresh policy for lerobot-train: the base VLM and the dataset's statistics
                low, high = action_range(dataset_stats, config.allow_constant_dims)
                s_low = s_high = None
                if config.use_state:
                    s_low, s_high = _stat(dataset_stats, OBS_STATE, "min"), _stat(dataset_stats, OBS_STATE, "max")
                policy_config = config.to_policy_config(low, high, s_low, s_high)
                self.model = VLA0Model.from_pretrained(config.base_model, policy_config)
            self.vlm = self.model.vlm  # a submodule: LeRobot's optimiser, .to(device) and state_dict see it
        self._camera_keys = config.camera_keys  # LeRobot's keys of the images the prompt shows, in order
        self._streams: list = []  # per sample of the batch: an EpisodeStream, or a PolicyClient in server mode
        self._threads: tuple[int, ThreadPoolExecutor] | None = None  # server mode: (workers, pool), one per connection

    @property
    def local(self) -> Policy:
        """The vla0 ``Policy`` around this model (decode counters, repaired outputs)."""
        if self.model is None:
            raise RuntimeError("this policy acts through a server (policy.server_url); it has no local model")
        if self._local is None:
            self._local = Policy(self.model, self.config.ensemble())
        return self._local

    # -- persistence -----------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: VLA0Config | None = None, **kwargs):
        folder = Path(pretrained_name_or_path).expanduser()
        if not folder.is_dir():
            from huggingface_hub import snapshot_download

            folder = Path(snapshot_download(str(pretrained_name_or_path), revision=kwargs.get("revision")))
        if config is None:
            config = VLA0Config.from_pretrained(folder)
        kwargs = {k: v for k, v in kwargs.items() if k in ("dataset_stats", "dataset_meta")}
        checkpoint = None if config.server_url else folder / CHECKPOINT_DIR
        if checkpoint is not None and not checkpoint.is_dir():
            raise FileNotFoundError(f"{folder} is not a vla0 policy folder: {CHECKPOINT_DIR}/ is missing "
                                    "(make one with `vla0 export lerobot CKPT --out DIR`)")  # fmt: skip
        policy = cls(config, checkpoint=checkpoint, **kwargs)
        policy.to(config.device)
        policy.eval()
        return policy

    def _save_pretrained(self, save_directory: Path, state_dict: dict | None = None) -> None:
        self.config._save_pretrained(save_directory)
        if self.model is None:
            return  # a server client: the weights live on the server
        target = Path(save_directory) / CHECKPOINT_DIR
        if state_dict is not None:  # gathered by the trainer (FSDP): the VLM's own keys, without our prefix
            vlm_state = {k.removeprefix("vlm."): v for k, v in state_dict.items() if k.startswith("vlm.")}
            self.model.vlm.save_pretrained(target, state_dict=vlm_state)
            self.model.processor.save_pretrained(target)
            self.model.config.save(target)
        else:
            self.model.save_pretrained(target)

    # -- training --------------------------------------------------------------------
    def get_optim_params(self) -> dict:
        return self.parameters()

    def forward(self, batch: dict, reduction: str = "mean") -> tuple[torch.Tensor, dict]:
        if self.model is None:
            raise RuntimeError("a policy that acts through a server cannot be trained")
        if reduction != "mean":
            raise ValueError(f"vla0's loss is a mean over the action tokens of the batch; reduction={reduction!r}")
        observations = to_observations(batch, self._camera_keys, self.model.config.prompt.use_state)
        actions = target_actions(batch)
        # the augmentation's randomness comes from torch's generator, which lerobot-train seeds
        rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        feats = [self.model.encode({**obs, "actions": a}, train=self.training, rng=rng)
                 for obs, a in zip(observations, actions)]  # fmt: skip
        loss = self.model.loss(self.model.collate(feats, "right"))
        return loss, {}

    # -- acting ----------------------------------------------------------------------
    def reset(self) -> None:
        if self.model is None:  # keep the connections; each starts a new episode on the server
            for client in self._streams:
                client.reset()
        else:
            self._streams = []

    def _observations(self, batch: dict) -> list[dict]:
        with_state = self.model.config.prompt.use_state if self.model is not None else self.config.use_state
        observations = to_observations(batch, self._camera_keys, with_state)
        if self.config.instruction is not None:
            for obs in observations:
                obs[INSTRUCTION] = self.config.instruction
        return observations

    def _clients_for(self, n: int) -> list:
        from vla0.serve.client import PolicyClient

        while len(self._streams) < n:
            self._streams.append(PolicyClient(self.config.server_url, token=self.config.server_token))
        return self._streams[:n]

    def _ask_server(self, observations: list[dict], ask) -> list:
        """``ask(client, wire_obs)`` on every sample's connection at once: requests that wait on the server
        together are decoded in one batch there (asked in turn, each would be a batch of one)."""
        clients, wires = self._clients_for(len(observations)), [to_wire(o) for o in observations]
        if len(clients) == 1:
            return [ask(clients[0], wires[0])]
        if self._threads is None or self._threads[0] < len(clients):
            if self._threads is not None:
                self._threads[1].shutdown()
            self._threads = (len(clients), ThreadPoolExecutor(len(clients), thread_name_prefix="vla0-client"))
        return list(self._threads[1].map(ask, clients, wires))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, **kwargs) -> torch.Tensor:
        observations = self._observations(batch)
        if self.model is None:
            chunks = self._ask_server(observations, lambda client, obs: client.predict_chunk(obs))
        else:
            chunks = [row.actions for row in self.local.predict_chunks(observations)]
        return torch.as_tensor(np.stack(chunks), dtype=torch.float32)

    @torch.no_grad()
    def select_action(self, batch: dict, **kwargs) -> torch.Tensor:
        observations = self._observations(batch)
        if self.model is None:
            actions = self._ask_server(observations, lambda client, obs: client.act(obs))
            return torch.as_tensor(np.stack(actions), dtype=torch.float32)
        if len(self._streams) != len(observations):  # a new episode, or another number of environments
            self._streams = [EpisodeStream(self.local.ensembler.config) for _ in observations]
        refill(self.local, self._streams, observations)  # one batched decode for the samples whose queue ran dry
        actions = [stream.act(obs) for stream, obs in zip(self._streams, observations)]
        return torch.as_tensor(np.stack(actions), dtype=torch.float32)
