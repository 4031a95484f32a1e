"""Files in, results out: GT bundles and reference files, prediction loading, the planning and NaviTrace
evaluations, reports, result files and tables."""
