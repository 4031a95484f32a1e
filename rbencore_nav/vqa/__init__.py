"""Reasoning primitives by visual question answering: the paper's prompt, the response parser, backends
(transformers, OpenAI-compatible, precomputed) and cached, resumable runs."""
