"""Jobs: plan -> read -> pack -> compute -> write, resumable and safe to share a folder,
and their kinds (cache, synth, fit, demo)."""
