"""Who may talk to the robot: certificates (``pki``) and their zenoh configuration (``zenoh_config``)."""
