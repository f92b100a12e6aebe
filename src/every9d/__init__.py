"""every9d: consistent 9D object poses from casual object-centric videos.

Sub-packages, from the bottom up (each imports only from those above it in this list):
geometry, orientation, formats, evaluation, data, reconstruction, features, alignment,
clustering, pipeline, cli.
"""

__version__ = "0.1.0"
