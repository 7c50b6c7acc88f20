"""Layer 6, the studies: configuration, running, caching and writing the study kinds."""
