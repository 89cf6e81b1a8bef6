"""Launch files, parameter files and the process supervisor that runs the whole loop."""
