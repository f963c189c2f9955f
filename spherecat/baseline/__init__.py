"""The central baseline that the sphere model is measured against."""
