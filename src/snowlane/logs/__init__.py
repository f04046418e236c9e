"""Recording: the MCAP trajectory dataset, rerun recordings, readers and the review command."""
