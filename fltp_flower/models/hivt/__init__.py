"""models/hivt."""
