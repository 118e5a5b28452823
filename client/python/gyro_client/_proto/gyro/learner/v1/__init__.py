"""Generated package (client/python/generate_stubs.sh); do not edit."""
