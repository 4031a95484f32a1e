"""NaviTrace (Hugging Face parquet) -> navigation demonstrations with VQA primitives; the scene-grouped holdout;
the bundled-sample generator."""
