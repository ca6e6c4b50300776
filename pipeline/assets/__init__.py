"""Data files the code needs: the iiwa 7 R800 URDF."""
