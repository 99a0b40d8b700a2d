"""Deployment: the robot bridge (the one process that talks to the arm), its safety limits, and the
policy runner that streams timed targets to it over the LCM bus."""
