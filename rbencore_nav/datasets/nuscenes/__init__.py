"""nuScenes language annotations (GPT-Driver / Agent-Driver format) -> reasoning-primitive demonstrations and
planning GT bundles; the bundled-sample generator."""
