# No logging (results files are still written)
backend: none
