"""Dataset adapters, one sub-package per dataset: nuScenes language annotations, NaviTrace, and highway-env
(expert demonstrations recorded in the environment)."""
