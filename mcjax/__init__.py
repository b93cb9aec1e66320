"""mcjax."""
