"""Fake laser sensors speaking the real protocols, for trying the system without hardware and for tests."""
