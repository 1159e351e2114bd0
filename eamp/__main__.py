from eamp.cli import app

app(prog_name="eamp")
