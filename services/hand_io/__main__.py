from grasp_stabilizer.services.hand_io.node import main

main()
