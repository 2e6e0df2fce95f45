"""inverse: fit wave inputs (droplets, heightfields) to caustic images with optimistix."""
