from glob import glob

from setuptools import find_packages, setup

package_name = 'eclips_disturbance'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/data', glob('data/*.npz')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ECLIPS developers',
    maintainer_email='dev@example.com',
    description='Telescope disturbance: LUVOIR-A pupil, synthetic OPD series, PCA, rosbag2 bags and the telescope node.',
    license='BSD-3-Clause',
    entry_points={
        'console_scripts': [
            'telescope_node = eclips_disturbance.telescope_node:main',
            'eclips_make_bags = eclips_disturbance.cli:make_bags_main',
            'eclips_import_series = eclips_disturbance.importer:main',
        ],
    },
)
