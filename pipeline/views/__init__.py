"""What people look at: figures and viewer recordings made from recordings and tables."""
