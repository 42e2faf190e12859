from llpl.cli import app

app()
