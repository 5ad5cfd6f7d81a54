"""client package; see README.md for what is in it so far."""
