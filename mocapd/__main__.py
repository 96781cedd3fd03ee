from mocapd.cli.main import console

console()
