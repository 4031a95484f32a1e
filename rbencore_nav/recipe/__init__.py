"""The R&B-EnCoRe recipe as a pipeline: config, data, base checkpoint, stages (warmstart, refine, bootstrap,
baselines), prediction, the embedded demo and ablation studies."""
