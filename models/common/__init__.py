"""What every model family shares: the text tokenizers, normalization and config (de)serialization."""
