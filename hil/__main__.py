from hil.cli import console

console()
