"""The operator's web page: `cell web` (cell/commands/web_cmd.py) serves `app.create_app`."""
