"""Dataset configs for ``python -m datagen.generate``: one ``get_config()`` a file."""
