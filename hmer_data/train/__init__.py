"""Training of the expert policies: behavioural cloning (hmer-train-bc)."""
