"""bro-console: supervised, probabilistic tissue-attachment mapping for robotic dissection."""

__version__ = "0.1.0"
