"""Command-line entry points (m3net-train, m3net-eval, m3net-predict, m3net-synth)."""
