"""The photo pipeline: the only part of recon that touches pycolmap, OpenCV, Open3D and images."""
