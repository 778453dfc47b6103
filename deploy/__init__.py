"""Running the piece across hosts: remote workers, service units, router configurations."""
