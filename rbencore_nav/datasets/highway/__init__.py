"""highway-env as a dataset: expert demonstrations recorded in the environment, with their texts and GT bundle."""
