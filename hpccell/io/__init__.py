"""Output writers: time series (CSV), plots, and (later) ParaView files and checkpoints."""
