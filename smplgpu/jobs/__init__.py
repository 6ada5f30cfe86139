"""Jobs: plan -> read -> pack -> compute -> write, resumable and safe to share a folder.

The protocol, one module a concept: `settings` (the common base), `plan` (Unit, the
plan of any kind and its resume check), `ledger` (the one claim loop), `commit` (the
one "not ours / writing / rename / done" path), `fingerprint`, `manifest`, `files`
(locks, paths, discovery, reserved names), `errors`, `summary`, `kind` (what a kind
implements) and `run` (`run_job`, the order every job follows); `distributed` runs
units on workers through the protocol alone. The kinds: `cache`, `fit`, `synth`;
`demo` commits through the same path; `dataset` reads finished synth datasets."""
