"""Command-line tools that sit beside the daemon (they may start the simulator)."""
