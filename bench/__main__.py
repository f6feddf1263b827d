from bench.cli.main import console

console()
