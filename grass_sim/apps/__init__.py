"""The command-line applications: `grass-sim` (cli), offline replay, built-in scenarios and
the map pictures."""
