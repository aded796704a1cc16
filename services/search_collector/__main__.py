from grasp_stabilizer.services.search_collector.node import main

main()
