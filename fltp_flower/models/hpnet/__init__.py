"""models/hpnet."""
