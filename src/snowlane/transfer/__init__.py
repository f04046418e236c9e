"""Transfer from sim to a real car: recordings as data, identification, perception adaptation, fine-tuning.

Reads only what a car records (``session.mcap``), never truth files or reality profiles."""
