from services.hand_io.node import main

main()
