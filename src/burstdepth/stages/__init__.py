"""Pipeline stages, each a function from one artifact to the next."""
