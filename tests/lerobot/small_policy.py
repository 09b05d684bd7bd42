"""The LeRobot adapter tests' policy: a DiffusionPolicy built from its config on CPU (state-only
inputs as for a state-based PushT, random weights, nothing downloaded, a small U-Net, few DDIM
steps). Shared by test_monitored_policy.py and sampling_cost.py."""

from __future__ import annotations

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

#: robot state size, environment state size, action size |A|
STATE, ENV, A = 2, 4, 2
#: horizon h, n_action_steps k, n_obs_steps, DDIM steps
H, K, N_OBS, STEPS = 16, 8, 2, 5


def make_policy(seed: int = 0, horizon: int = H, n_action_steps: int = K, steps: int = STEPS) -> DiffusionPolicy:
    """A small DiffusionPolicy in eval mode, its weights drawn from `seed`."""
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(A,))},
        horizon=horizon,
        n_action_steps=n_action_steps,
        n_obs_steps=N_OBS,
        down_dims=(32, 64),
        diffusion_step_embed_dim=32,
        num_inference_steps=steps,
        noise_scheduler_type="DDIM",
        device="cpu",
    )
    torch.manual_seed(seed)
    return DiffusionPolicy(cfg).eval()


def observation(rng: np.random.Generator) -> dict:
    """One normalised observation batch of size 1, as LeRobot's preprocessor hands it to the policy."""
    return {
        "observation.state": torch.from_numpy(rng.normal(size=(1, STATE)).astype(np.float32)),
        "observation.environment_state": torch.from_numpy(rng.normal(size=(1, ENV)).astype(np.float32)),
    }
