"""Networks: conditional generators g(z, condition), controllers pi(image), discriminators."""
