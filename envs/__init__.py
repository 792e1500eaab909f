"""cai_envs: environments with exact ground-truth influence labels for sb3-cai."""
