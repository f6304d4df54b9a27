"""Built-in servo scenarios: data files only (``paper-*.toml`` probe guidance, ``instrument/*.toml``
instrument guidance), read by :func:`usvs.render.presets.load_toml_scenario`."""
