"""The command-line tools of the simulator (``fjsac-export``, ...): flags in, library calls, files out."""
