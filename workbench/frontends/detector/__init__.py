"""Boxes from the image: a detector trained on the project's renders (issue 42)."""
