"""The operator's web page: `cell web` (cell/cli/commands/web_cmd.py) serves `app.create_app`."""
